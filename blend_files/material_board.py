"""Material boards: one Cornell box per BSDF setting, for the Cycles/Mitsuba agreement check.

    python -m blend_files.material_board --board metal --out board.blend [--resolution 64]

A board is the open Cornell box (``testing/blender_parts.py``) with a block and a tilted panel
wearing one material: a Principled BSDF of ``BOARDS`` (the Oren-Nayar board's panel is a Diffuse
BSDF with a Roughness) or a node of ``NODE_BOARDS`` as Blender creates it (its default
distribution, Multiscatter GGX, unless ``distribution`` says otherwise), lit by the ceiling area light or, with ``sphere_light``, by a point light of radius
0.15 (Soft Falloff off); lights are hidden from the camera, as Blender creates area lights, so no
light's edge dominates a region's noise.  Flat-shaded boxes only (smooth shading has its own
open question, docs/conventions.md).  Not part of the training set: the boards are written where
``--out`` says, never into this folder (``trainer/data/trainset.py`` trains on every .blend here).
``tests/test_principled_agreement.py`` renders them.
"""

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
                                                                 Color=(0.7, 0.7, 0.7, 1.0))}


def board(name, resolution=24, distribution="MULTI_GGX", sphere_light=False):
    """Reset Blender and build the board ``name`` of ``BOARDS`` or ``NODE_BOARDS`` with ``distribution``."""
    if name not in BOARDS and name not in NODE_BOARDS:
        raise ValueError(f"unknown board {name!r}; known: {', '.join([*BOARDS, *NODE_BOARDS])}")
    scene = parts.new_scene(resolution)
    parts.cornell_box(scene, None if sphere_light else 40.0, light_size=0.6)
    if sphere_light:
        bulb = parts.light(scene, "POINT", "Bulb", (0.3, -0.4, 1.6), 60.0, shadow_soft_size=0.15)
        bulb.data.use_soft_falloff = False
    for light in (o for o in scene.objects if o.type == "LIGHT"):
        light.visible_camera = False
    material = _material(name, distribution)
    # 2 mm above the floor: a glass block's bottom face in the floor's plane is hit by either
    # surface depending on each renderer's rounding (docs/conventions.md, coplanar faces).
    parts.box(scene, "Block", (0.9, 0.9, 0.9), (0.0, 0.1, 0.452), material, rotation_deg=(0, 0, 30))
    panel = PANELS[name]() if name in PANELS else material
    parts.box(scene, "Panel", (1.6, 0.05, 1.2), (0.0, 0.8, 0.9), panel, rotation_deg=(-20, 0, 0))
    return scene


def _material(name, distribution):
    if name in BOARDS:
        material = parts.principled(name.title(), **BOARDS[name])
        material.node_tree.nodes["Principled BSDF"].distribution = distribution
        return material
    idname, inputs = NODE_BOARDS[name]
    material = bpy.data.materials.new(name.title())
    node = material.node_tree.nodes.new(idname)
    node.distribution = distribution
    for socket, value in inputs.items():
        node.inputs[socket].default_value = value
    output = next(n for n in material.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    material.node_tree.links.new(node.outputs[0], output.inputs["Surface"])
    return material


def main(argv):
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--board", choices=[*BOARDS, *NODE_BOARDS], required=True)
    parser.add_argument("--out", required=True, help="the .blend file to write")
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--distribution", choices=["MULTI_GGX", "GGX"], default="MULTI_GGX")
    parser.add_argument("--sphere-light", action="store_true")
    args = parser.parse_args(argv)
    board(args.board, args.resolution, args.distribution, args.sphere_light)
    print(parts.save(args.out))


if __name__ == "__main__":
    main(sys.argv[1:])
