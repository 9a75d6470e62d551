"""Procedural random training scenes: geometry, materials, lights and camera drawn from one seed.

    python -m blend_files.random_scene --seed 7 [--out DIR] [--resolution 64] [--count 1] [--hard]

The paper names random scenes as future work; these give the forest more variety than ten hand-made
scenes.  A scene is a room (open front, random size and wall colours) with 2-6 objects (box, ball,
torus) of random materials - diffuse, smooth or rough metal, glass - standing on the floor, lit by
one or two area lights of random size (small bright to large dim) and, half of the time, a dim
constant world, seen by a camera at the open front looking in.  Only exactly translatable materials
and lights are drawn (see ``make_scenes.py``), with the building blocks of
``testing/blender_parts.py``; the same seed always gives the same scene.

``hard=True`` (the agreement fuzzing's scenes, ``python -m bench.blender --suite fuzz``) adds one to
three of ``HARD_FEATURES``, the conventions where Cycles and a Mitsuba translation can part:
an area light inside a closed glass box, an open water sheet over part of the floor, a light
facing the camera, nested glass, a thin glass slab, two mirrors facing each other; it also draws
each light's ``visible_camera`` and, one time in four each, scales the whole scene by 1e-3 or 1e3
(light powers by the square, so the image stays the same).  The draws come after the plain
scene's, so a seed's plain scene is the same with or without them.
"""

import pathlib
import sys

import numpy as np

from testing import blender_parts as blocks

HERE = pathlib.Path(__file__).resolve().parent

# Boxes stand this far above the floor: a bottom face coplanar with the floor is hit by either,
# depending on each renderer's rounding (a glass box with a light inside, at 1e3 scale, made
# Cycles 7% darker than Mitsuba, which normalises the scene to unit size).
GAP = 0.002
# Ceiling lights hang 1 cm apart in height for the same reason: two overlapping coplanar lights
# made Cycles 5-12% brighter than Mitsuba (fuzz seed 72).


def random_material(rng, name):
    kind = rng.choice(["diffuse", "metal", "glass"], p=[0.5, 0.3, 0.2])
    color = tuple(rng.uniform(0.2, 0.9, 3))
    if kind == "diffuse":
        return blocks.diffuse(name, color)
    if kind == "metal":
        return blocks.metal(name, color, rng.choice([0.0, rng.uniform(0.1, 0.6)]))
    return blocks.glass(name, rng.uniform(1.3, 1.7))


def random_object(scene, rng, i, half):
    """One object standing on the floor inside the room's ``half`` extents (x, y)."""
    material = random_material(rng, f"Mat{i}")
    x, y = rng.uniform(-0.7, 0.7) * half[0], rng.uniform(-0.6, 0.7) * half[1]
    size = rng.uniform(0.2, 0.5)
    shape = rng.choice(["box", "sphere", "torus"])
    if shape == "box":
        height = size * rng.uniform(0.6, 2.5)
        blocks.box(scene, f"Obj{i}", (size, size, height), (x, y, height / 2 + GAP), material,
                   (0, 0, rng.uniform(0, 90)))
    elif shape == "sphere":
        blocks.sphere(scene, f"Obj{i}", size / 2, (x, y, size / 2), material, subdivisions=2)
    else:
        minor = size * 0.15
        blocks.torus(scene, f"Obj{i}", size / 2, minor, (x, y, minor + 0.01), material,
                     (0, 0, rng.uniform(0, 90)), segments=(24, 8))


def emitter_in_glass(scene, rng, room):
    size = rng.uniform(0.3, 0.6)
    x, y = _floor_spot(rng, room)
    blocks.box(scene, "HardCase", (size, size, size), (x, y, size / 2 + GAP), blocks.glass("HardCaseGlass", rng.uniform(1.3, 1.7)))
    blocks.area_light(scene, "HardInner", (x, y, size * rng.uniform(0.3, 0.7)), rng.uniform(10, 40), size * 0.4,
                      rotation_deg=(rng.choice([0, 90, 180]), 0, rng.uniform(0, 90)))


def water_sheet(scene, rng, room):
    """A flat, one-sided water surface (its normal up or down) over part of the floor."""
    width, depth, height = room
    hx, hy, z = rng.uniform(0.2, 0.45) * width, rng.uniform(0.2, 0.45) * depth, rng.uniform(0.15, 0.6) * height
    x, y = _floor_spot(rng, room)
    corners = [(-hx, -hy, 0), (hx, -hy, 0), (hx, hy, 0), (-hx, hy, 0)]
    face = (0, 1, 2, 3) if rng.random() < 0.5 else (3, 2, 1, 0)
    blocks.mesh_object(scene, "HardWater", corners, [face], blocks.glass("HardWaterGlass", 1.33), (x, y, z))


def facing_light(scene, rng, room):
    """An area light turned towards the camera (local -Z along -Y, tilted)."""
    width, depth, height = room
    blocks.area_light(scene, "HardFacing", (rng.uniform(-0.3, 0.3) * width, rng.uniform(0.0, 0.4) * depth,
                                            rng.uniform(0.3, 0.7) * height), rng.uniform(5, 30), rng.uniform(0.1, 0.5),
                      rotation_deg=(-90 + rng.uniform(-30, 30), 0, rng.uniform(-30, 30)), disk=bool(rng.integers(2)))


def nested_glass(scene, rng, room):
    """A glass ball inside a glass box (two interfaces, each against IOR 1 in Blender's terms)."""
    size = rng.uniform(0.35, 0.6)
    x, y = _floor_spot(rng, room)
    blocks.box(scene, "HardOuter", (size, size, size), (x, y, size / 2 + GAP), blocks.glass("HardOuterGlass", rng.uniform(1.3, 1.7)))
    blocks.sphere(scene, "HardNested", size * rng.uniform(0.2, 0.45), (x, y, size / 2 + GAP),
                  blocks.glass("HardNestedGlass", rng.uniform(1.2, 2.0)), subdivisions=2)


def thin_slab(scene, rng, room):
    """A standing glass pane 5-20 mm thick."""
    width, depth, height = room
    x, y = _floor_spot(rng, room)
    pane = (rng.uniform(0.4, 0.8), rng.uniform(0.005, 0.02), rng.uniform(0.4, 0.9) * height)
    blocks.box(scene, "HardSlab", pane, (x, y, pane[2] / 2 + GAP), blocks.glass("HardSlabGlass", rng.uniform(1.3, 1.7)),
               (0, 0, rng.uniform(-60, 60)))


def facing_mirrors(scene, rng, room):
    """Two smooth mirrors facing each other across the room, near the side walls."""
    width, depth, height = room
    mirror = blocks.metal("HardMirror", (0.9, 0.9, 0.9), 0.0)
    panel, y = (0.02, rng.uniform(0.3, 0.7) * depth, rng.uniform(0.3, 0.7) * height), rng.uniform(-0.2, 0.2) * depth
    for side in (-1, 1):
        blocks.box(scene, f"HardMirror{side:+d}", panel, (side * 0.45 * width, y, height / 2), mirror)


HARD_FEATURES = {f.__name__: f for f in (emitter_in_glass, water_sheet, facing_light, nested_glass, thin_slab,
                                         facing_mirrors)}


def _floor_spot(rng, room):
    return rng.uniform(-0.3, 0.3) * room[0], rng.uniform(-0.3, 0.3) * room[1]


def add_hard_features(scene, rng, room):
    """One to three ``HARD_FEATURES``, lights' camera visibility, and a scale of 1e-3, 1 or 1e3."""
    names = rng.choice(list(HARD_FEATURES), size=int(rng.integers(1, 4)), replace=False)
    for name in names:
        HARD_FEATURES[name](scene, rng, room)
    for obj in scene.objects:
        if obj.type == "LIGHT":
            obj.visible_camera = bool(rng.integers(2))
    scale = float(rng.choice([1e-3, 1.0, 1.0, 1e3]))
    if scale != 1.0:
        rescale(scene, scale)
    scene["autoblend_hard"] = ",".join(names) + ("" if scale == 1.0 else f",scale {scale:g}")


def rescale(scene, s):
    """Scale every length by ``s`` and every light's power by ``s**2``: the same image."""
    for obj in scene.objects:
        obj.location = obj.location * s
        if obj.type == "CAMERA":
            obj.data.clip_start *= s
            obj.data.clip_end *= s
        else:
            obj.scale = obj.scale * s
        if obj.type == "LIGHT":
            obj.data.energy *= s * s


def build(seed, resolution=blocks.DEFAULT_RESOLUTION, hard=False):
    """Reset Blender and build the random scene of ``seed`` (with ``HARD_FEATURES`` when ``hard``);
    returns the scene.  ``scene["autoblend_hard"]`` names what ``hard`` added."""
    rng = np.random.default_rng(seed)
    scene = blocks.new_scene(resolution)
    scene.name = f"random_{seed}"
    width, depth, height = rng.uniform(1.6, 3.0), rng.uniform(1.6, 3.0), rng.uniform(1.6, 2.6)
    walls = {face: blocks.diffuse(f"Wall_{face}", tuple(rng.uniform(0.1, 0.85, 3)))
             for face in ("floor", "ceiling", "back", "left", "right")}
    blocks.room(scene, "Room", (width, depth, height), walls)
    for i in range(int(rng.integers(2, 7))):
        random_object(scene, rng, i, (width / 2, depth / 2))
    for i in range(int(rng.integers(1, 3))):
        size = float(np.exp(rng.uniform(np.log(0.08), np.log(0.4 * min(width, depth)))))
        power = 40.0 * size ** 0.5 * rng.uniform(0.5, 2.0)  # small lights are brighter per area
        blocks.area_light(scene, f"Light{i}", (rng.uniform(-0.3, 0.3) * width, rng.uniform(-0.3, 0.3) * depth,
                                               height - 0.02 - 0.01 * i), power, size, disk=bool(rng.integers(2)))
    if rng.random() < 0.5:
        blocks.world_color(scene, tuple(rng.uniform(0.0, 0.05, 3)))
    distance = depth / 2 + rng.uniform(1.2, 2.0)
    blocks.camera(scene, (rng.uniform(-0.2, 0.2) * width, -distance, rng.uniform(0.6, 0.9) * height),
                  (90 - rng.uniform(0, 12), 0, 0), lens=rng.uniform(24, 40))
    if hard:
        add_hard_features(scene, rng, (width, depth, height))
    return scene


def main(argv):
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the first scene")
    parser.add_argument("--count", type=int, default=1, help="number of scenes (seeds seed, seed+1, ...)")
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "random")
    parser.add_argument("--resolution", type=int, default=blocks.DEFAULT_RESOLUTION)
    parser.add_argument("--hard", action="store_true", help="add the agreement fuzzing's hard features")
    args = parser.parse_args(argv)
    for seed in range(args.seed, args.seed + args.count):
        build(seed, args.resolution, args.hard)
        print(blocks.save(args.out / f"random_{seed}.blend"), flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
