"""Procedural random training scenes: geometry, materials, lights and camera drawn from one seed.

    python blend_files/random_scene.py --seed 7 [--out DIR] [--resolution 64] [--count 1]

The paper names random scenes as future work; these give the forest more variety than ten hand-made
scenes.  A scene is a room (open front, random size and wall colours) with 2-6 objects (box, ball,
torus) of random materials - diffuse, smooth or rough metal, glass - standing on the floor, lit by
one or two area lights of random size (small bright to large dim) and, half of the time, a dim
constant world, seen by a camera at the open front looking in.  Only exactly translatable materials
and lights are drawn (see ``make_scenes.py``); the same seed always gives the same scene.
"""

import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import make_scenes as blocks  # noqa: E402  (the building blocks, beside this file)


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
        blocks.box(scene, f"Obj{i}", (size, size, height), (x, y, height / 2), material,
                   (0, 0, rng.uniform(0, 90)))
    elif shape == "sphere":
        blocks.sphere(scene, f"Obj{i}", size / 2, (x, y, size / 2), material, subdivisions=2)
    else:
        minor = size * 0.15
        blocks.torus(scene, f"Obj{i}", size / 2, minor, (x, y, minor + 0.01), material,
                     (0, 0, rng.uniform(0, 90)), segments=(24, 8))


def build(seed, resolution=blocks.DEFAULT_RESOLUTION):
    """Reset Blender and build the random scene of ``seed``; returns the scene."""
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
                                               height - 0.02), power, size, disk=bool(rng.integers(2)))
    if rng.random() < 0.5:
        blocks.world_color(scene, tuple(rng.uniform(0.0, 0.05, 3)))
    distance = depth / 2 + rng.uniform(1.2, 2.0)
    blocks.camera(scene, (rng.uniform(-0.2, 0.2) * width, -distance, rng.uniform(0.6, 0.9) * height),
                  (90 - rng.uniform(0, 12), 0, 0), lens=rng.uniform(24, 40))
    return scene


def main(argv):
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the first scene")
    parser.add_argument("--count", type=int, default=1, help="number of scenes (seeds seed, seed+1, ...)")
    parser.add_argument("--out", type=pathlib.Path, default=blocks.HERE / "random")
    parser.add_argument("--resolution", type=int, default=blocks.DEFAULT_RESOLUTION)
    args = parser.parse_args(argv)
    for seed in range(args.seed, args.seed + args.count):
        build(seed, args.resolution)
        print(blocks.save(args.out / f"random_{seed}.blend"), flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
