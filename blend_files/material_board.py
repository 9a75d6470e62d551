"""Material boards: one Cornell box per BSDF setting, for the Cycles/Mitsuba agreement check.

    python -m blend_files.material_board --board metal --out board.blend [--resolution 64]

A board is the open Cornell box (``testing/blender_parts.py``) with a block and a tilted panel
wearing one material: a Principled BSDF of ``BOARDS`` (the Oren-Nayar board's panel is a Diffuse
BSDF with a Roughness, the coat board's glows with the emission board's material) or a node of ``NODE_BOARDS`` as Blender creates it (its default
distribution, Multiscatter GGX, unless ``distribution`` says otherwise), lit by the ceiling area light or, with ``sphere_light``, by a point light of radius
0.15 (Soft Falloff off); lights are hidden from the camera, as Blender creates area lights, so no
light's edge dominates a region's noise.  Flat-shaded boxes only (smooth shading has its own
open question, docs/conventions.md).  Not part of the training set: the boards are written where
``--out`` says, never into this folder (``trainer/data/trainset.py`` trains on every .blend here).
``tests/test_principled_agreement.py`` renders them.

Camera and light boards (``SETUP_BOARDS``) are the default board with one camera or light setting,
not a material: ``border`` (a render border off the frame's centre), ``ortho`` (an orthographic
camera) and ``sun`` (Blender's default sun, 0.526 deg, shining in through the open front).  They
are variants rather than objects on a board because each changes the whole frame; ``python -m
bench.blender --suite boards`` measures them when named (``--scenes border,ortho,sun``), and
``tests/test_camera_border_ortho.py`` and ``tests/test_sun.py`` test the same settings on their own
rooms.
"""

import math

import sys

import bpy

from testing import blender_parts as parts

BOARDS = {
    "default": {},
    "rough": {"Base Color": (0.2, 0.5, 0.8, 1.0), "Roughness": 0.9, "Specular IOR Level": 1.0},
    "metal": {"Base Color": (0.9, 0.6, 0.3, 1.0), "Metallic": 1.0, "Roughness": 0.35,
              "Specular Tint": (1.0, 0.8, 0.6, 1.0)},
    "oren_nayar": {"Base Color": (0.8, 0.5, 0.3, 1.0), "Diffuse Roughness": 1.0},
    # Principled glass (Transmission Weight 1): white reflection, sqrt(Base Color) per crossing.
    "glass_principled": {"Transmission Weight": 1.0, "Base Color": (0.9, 0.6, 0.35, 1.0), "Roughness": 0.45},
    "glass_principled_smooth": {"Transmission Weight": 1.0, "Base Color": (0.9, 0.6, 0.35, 1.0), "Roughness": 0.0,
                                "IOR": 1.45},
    # Emission beside the default layers: the block and the panel glow (both sides: the panel's
    # back lights the wall behind it) and reflect the ceiling light and each other.
    "emission": {"Base Color": (0.5, 0.6, 0.7, 1.0), "Emission Color": (1.0, 0.55, 0.25, 1.0),
                 "Emission Strength": 0.8},
    # A tinted rough coat over a red base (the default specular layer under it): car paint; its
    # panel glows as the emission board's does.
    "coat": {"Base Color": (0.7, 0.15, 0.1, 1.0), "Coat Weight": 1.0, "Coat Roughness": 0.15,
             "Coat Tint": (1.0, 0.85, 0.6, 1.0)},
    # Partial transmission over a little metal: 0.2 metal + 0.8 x (0.5 rough glass + 0.5 default layers).
    "transmission_partial": {"Transmission Weight": 0.5, "Metallic": 0.2, "Base Color": (0.9, 0.6, 0.35, 1.0),
                             "Roughness": 0.45},
    # Alpha 0.5 over the default layers: half the light passes the block and the panel unscattered.
    "alpha": {"Base Color": (0.3, 0.6, 0.8, 1.0), "Alpha": 0.5},
}
# Glossy and Glass nodes with the given inputs (rough: their Multiscatter GGX matters).
NODE_BOARDS = {
    "glass": ("ShaderNodeBsdfGlass", {"Color": (0.95, 0.85, 0.7, 1.0), "Roughness": 0.45, "IOR": 1.5}),
    "glossy": ("ShaderNodeBsdfGlossy", {"Color": (0.9, 0.6, 0.3, 1.0), "Roughness": 0.6}),
}
# The panel of a board wears the block's material, or this one.
PANELS = {"oren_nayar": lambda: parts.bsdf_material("Felt", "ShaderNodeBsdfDiffuse", Color=(0.3, 0.6, 0.8, 1.0),
                                                    Roughness=0.7),
          # One glass object, seen against a diffuse panel: light through two smooth glasses is
          # too noisy for a test-sized render.
          "glass_principled_smooth": lambda: parts.bsdf_material("Card", "ShaderNodeBsdfDiffuse",
                                                                 Color=(0.7, 0.7, 0.7, 1.0)),
          "coat": lambda: parts.principled("Emission", **BOARDS["emission"]),
          # The partly transmissive block before the alpha board's panel (one board for both: the tests' time is short).
          "transmission_partial": lambda: parts.principled("Alpha", **BOARDS["alpha"])}


def _border(scene):
    render = scene.render
    render.use_border = True
    render.border_min_x, render.border_max_x, render.border_min_y, render.border_max_y = 0.25, 0.875, 0.125, 0.625


def _ortho(scene):
    scene.camera.data.type, scene.camera.data.ortho_scale = "ORTHO", 2.4


def _sun(scene):
    # From behind the camera, 30 deg above the horizon: through the open front onto the block and walls.
    parts.light(scene, "SUN", "Sun", (0.0, -4.0, 3.0), 2.0, rotation_deg=(60, 0, 15), visible_camera=False,
                angle=math.radians(0.526))


SETUP_BOARDS = {"border": _border, "ortho": _ortho, "sun": _sun}


def board(name, resolution=24, distribution="MULTI_GGX", sphere_light=False):
    """Reset Blender and build the board ``name`` of ``BOARDS``, ``NODE_BOARDS`` (with ``distribution``)
    or ``SETUP_BOARDS`` (the default board with that setting)."""
    if name in SETUP_BOARDS:
        scene = board("default", resolution, distribution, sphere_light)
        SETUP_BOARDS[name](scene)
        return scene
    if name not in BOARDS and name not in NODE_BOARDS:
        raise ValueError(f"unknown board {name!r}; known: {', '.join([*BOARDS, *NODE_BOARDS, *SETUP_BOARDS])}")
    scene = parts.new_scene(resolution)
    parts.cornell_box(scene, None if sphere_light else 40.0, light_size=0.6)
    if sphere_light:
        bulb = parts.light(scene, "POINT", "Bulb", (0.3, -0.4, 1.6), 60.0, shadow_soft_size=0.15)
        bulb.data.use_soft_falloff = False
    for light in (o for o in scene.objects if o.type == "LIGHT"):
        light.visible_camera = False
    material = board_material(name, distribution)
    # 2 mm above the floor: a glass block's bottom face in the floor's plane is hit by either
    # surface depending on each renderer's rounding (docs/conventions.md, coplanar faces).
    parts.box(scene, "Block", (0.9, 0.9, 0.9), (0.0, 0.1, 0.452), material, rotation_deg=(0, 0, 30))
    panel = PANELS[name]() if name in PANELS else material
    parts.box(scene, "Panel", (1.6, 0.05, 1.2), (0.0, 0.8, 0.9), panel, rotation_deg=(-20, 0, 0))
    return scene


def board_material(name, distribution="MULTI_GGX", **changes):
    """The material of the board ``name`` of ``BOARDS`` or ``NODE_BOARDS``, with ``changes`` to its
    socket values (the random scenes draw colours and roughness)."""
    if name in BOARDS:
        material = parts.principled(name.title(), **{**BOARDS[name], **changes})
        material.node_tree.nodes["Principled BSDF"].distribution = distribution
        return material
    idname, inputs = NODE_BOARDS[name]
    material = bpy.data.materials.new(name.title())
    node = material.node_tree.nodes.new(idname)
    node.distribution = distribution
    for socket, value in {**inputs, **changes}.items():
        node.inputs[socket].default_value = value
    output = next(n for n in material.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    material.node_tree.links.new(node.outputs[0], output.inputs["Surface"])
    return material


def main(argv):
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--board", choices=[*BOARDS, *NODE_BOARDS, *SETUP_BOARDS], required=True)
    parser.add_argument("--out", required=True, help="the .blend file to write")
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--distribution", choices=["MULTI_GGX", "GGX"], default="MULTI_GGX")
    parser.add_argument("--sphere-light", action="store_true")
    args = parser.parse_args(argv)
    board(args.board, args.resolution, args.distribution, args.sphere_light)
    print(parts.save(args.out))


if __name__ == "__main__":
    main(sys.argv[1:])
