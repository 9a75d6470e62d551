"""Build the ten training scenes of Auto-blend and save each as ``blend_files/<name>.blend``.

    python -m blend_files.make_scenes [--out DIR] [--resolution 64] [name ...]     (bpy module)
    PYTHONPATH=. blender -b --python-use-system-env --python-exit-code 1 \
        --python blend_files/make_scenes.py -- [...]                               (Blender)

from the repository root (the building blocks are ``testing/blender_parts.py``).

Every scene is built procedurally here (a few thousand triangles at most) and uses only what the
exporter translates exactly (addon/core/SCENE_PACKAGE.md): Diffuse, Glossy (GGX) and Glass BSDFs,
area lights with Normalize on, a constant or azimuth-only environment world.  No point or spot
light appears next to a delta surface: a delta light seen through glass or a mirror (LS+DE with a
point light) is a path no path tracer can find, so the reference would lack light that SPPM shows.
Lights mix small bright ones (where photon mapping tends to win on caustics) and large ones (where
path tracing tends to win).
"""

import pathlib
import sys

import bpy
import numpy as np

from testing.blender_parts import (DEFAULT_RESOLUTION, area_light, box, camera, cornell_box, diffuse,
                                   environment_world, glass, heightfield, metal, new_scene, room, save,
                                   sphere, torus, world_color, write_image)

HERE = pathlib.Path(__file__).resolve().parent
SKY_FILE = "sky.exr"


# ---- the ten scenes ---------------------------------------------------------------------------

def cornell_diffuse(scene, assets):
    """Diffuse only, one large ceiling light: path tracing's home ground."""
    white = cornell_box(scene, light_power=60.0, light_size=1.0)
    box(scene, "Tall", (0.55, 0.55, 1.2), (-0.4, 0.35, 0.6), white, (0, 0, 20))
    box(scene, "Short", (0.55, 0.55, 0.55), (0.4, -0.3, 0.275), diffuse("Blue", (0.2, 0.3, 0.8)), (0, 0, -15))


def mirror_glass_box(scene, assets):
    """Mirror side walls, a glass block and a glass ball: specular-dominated, a small light."""
    white = diffuse("White", (0.8, 0.8, 0.8))
    mirror = metal("Mirror", (0.92, 0.92, 0.92), 0.0)
    room(scene, "Walls", (2, 2, 2), {"floor": white, "ceiling": white, "back": white, "left": mirror, "right": mirror})
    camera(scene, (0, -3.6, 1.0), (90, 0, 0))
    area_light(scene, "Key", (0.3, 0.2, 1.98), 25.0, 0.25)
    world_color(scene, (0.02, 0.025, 0.03))
    clear = glass("Glass", 1.5)
    box(scene, "Block", (0.5, 0.5, 0.9), (-0.45, 0.3, 0.45), clear, (0, 0, 30))
    sphere(scene, "Ball", 0.35, (0.45, -0.2, 0.35), clear)


def caustic_sphere(scene, assets):
    """A glass ball on a diffuse floor under a small bright light: a sharp LSSDE caustic."""
    white = diffuse("Floor", (0.75, 0.75, 0.7))
    room(scene, "Stage", (4, 4, 3), {"floor": white, "ceiling": white, "back": diffuse("Back", (0.5, 0.6, 0.7)),
                                     "left": white, "right": white})
    camera(scene, (0, -3.0, 1.6), (65, 0, 0), lens=40.0)
    area_light(scene, "Spot", (-0.6, 0.0, 2.2), 30.0, 0.12, rotation_deg=(0, -15, 0), disk=True)
    sphere(scene, "Ball", 0.45, (0.1, 0.3, 0.45), glass("Glass", 1.5))
    world_color(scene, (0.0, 0.0, 0.0))


def water_pool(scene, assets):
    """A wavy water surface over a tiled pool floor: caustics seen through water (LSDSE)."""
    tiles, rim = diffuse("Tiles", (0.35, 0.65, 0.75)), diffuse("Rim", (0.8, 0.78, 0.7))
    room(scene, "Pool", (2.4, 2.4, 0.8), {"floor": tiles, "back": tiles, "left": tiles, "right": tiles,
                                          "front": tiles}, omit=("ceiling",))
    bpy.data.objects["Pool"].location.z = -0.8
    # Above the pool only: its face at y = 1.2 must not overlap the pool's back wall (coplanar faces
    # facing the same way are hit by either one, and Cycles then lost the light there).
    box(scene, "BackWall", (4, 0.1, 1.7), (0, 1.25, 0.85), rim)
    heightfield(scene, "Water", 2.4, 24, lambda x, y: 0.04 * np.sin(5 * x + 1) * np.cos(4 * y) + 0.02 * np.sin(9 * y),
                (0, 0, -0.08), glass("Water", 1.33))
    camera(scene, (0, -2.6, 1.6), (55, 0, 0), lens=32.0)
    area_light(scene, "Sun", (0.4, 0.2, 1.8), 60.0, 0.4, disk=True)
    world_color(scene, (0.03, 0.035, 0.05))


def glass_torus(scene, assets):
    """A tilted glass torus on a diffuse floor: caustics through a curved, doubly connected solid."""
    white = cornell_box(scene, light_power=30.0, light_size=0.3)
    torus(scene, "Torus", 0.5, 0.17, (0.0, 0.1, 0.45), glass("Glass", 1.5), rotation_deg=(60, 0, 25))
    box(scene, "Plinth", (0.4, 0.4, 0.1), (0.0, 0.1, 0.05), white)


def door_gap(scene, assets):
    """A dark room lit only through a narrow gap of a door from a bright room next door."""
    white, warm = diffuse("White", (0.8, 0.8, 0.8)), diffuse("Warm", (0.8, 0.6, 0.4))
    room(scene, "Rooms", (4, 2, 2), {"floor": warm, "ceiling": white, "back": white, "left": white,
                                      "right": white, "front": white}, omit=())
    # The partition at x = 0.5: a wall with a door opening of 0.6 m, the door itself ajar by 0.05 m.
    box(scene, "WallBack", (0.06, 1.0, 2.0), (0.5, 0.5, 1.0), white)
    box(scene, "WallFront", (0.06, 0.4, 2.0), (0.5, -0.8, 1.0), white)
    box(scene, "Lintel", (0.06, 0.6, 0.6), (0.5, -0.3, 1.7), white)
    box(scene, "Door", (0.04, 0.55, 1.4), (0.55, -0.3, 0.7), warm, (0, 0, 8))
    area_light(scene, "Lamp", (1.25, 0.0, 1.97), 300.0, 0.8)
    camera(scene, (-1.8, -0.8, 1.2), (85, 0, -65), lens=24.0)
    box(scene, "Table", (0.6, 0.6, 0.5), (-0.6, 0.3, 0.25), white)
    scene.world = None


def glossy_metals(scene, assets):
    """Rough and smooth metals under one small area light: glossy interreflections."""
    cornell_box(scene, light_power=20.0, light_size=0.2)
    sphere(scene, "Gold", 0.35, (-0.45, 0.2, 0.35), metal("Gold", (0.95, 0.7, 0.3), 0.25))
    sphere(scene, "Chrome", 0.3, (0.45, -0.2, 0.3), metal("Chrome", (0.9, 0.9, 0.9), 0.0))
    box(scene, "Copper", (0.4, 0.4, 0.8), (0.3, 0.55, 0.4), metal("Copper", (0.95, 0.5, 0.35), 0.45), (0, 0, 25))


def window_envmap(scene, assets):
    """A room lit by an environment map through a glazed window in its back wall."""
    white, floor = diffuse("White", (0.8, 0.8, 0.8)), diffuse("Floor", (0.6, 0.45, 0.3))
    room(scene, "Room", (3, 3, 2.2), {"floor": floor, "ceiling": white, "left": white, "right": white,
                                      "front": white}, omit=("back",))
    # The back wall, built around a window of 1.0 x 0.8 m.
    for name, size, location in (("Sill", (3, 0.1, 0.9), (0, 1.5, 0.45)), ("Top", (3, 0.1, 0.5), (0, 1.5, 1.95)),
                                 ("PierL", (1.0, 0.1, 0.8), (-1.0, 1.5, 1.3)), ("PierR", (1.0, 0.1, 0.8), (1.0, 1.5, 1.3))):
        box(scene, name, size, location, white)
    box(scene, "Pane", (1.0, 0.02, 0.8), (0, 1.5, 1.3), glass("Glass", 1.5))
    box(scene, "Cube", (0.5, 0.5, 0.5), (0.3, 0.2, 0.25), white, (0, 0, 30))
    camera(scene, (-0.6, -1.3, 1.3), (80, 0, -20), lens=22.0)
    sky_world(scene, assets / SKY_FILE)


def glass_enclosure(scene, assets):
    """A small light inside a hollow glass globe: every light path leaves through two interfaces."""
    white = cornell_box(scene, light_power=None)
    shell = glass("Glass", 1.5)
    sphere(scene, "GlobeOut", 0.36, (0, 0.1, 1.3), shell)
    sphere(scene, "GlobeIn", 0.33, (0, 0.1, 1.3), shell, inward=True)
    # As large as the globe allows: a path tracer must hit it through two interfaces.
    area_light(scene, "Bulb", (0, 0.1, 1.3), 15.0, 0.45, disk=True)
    box(scene, "Block", (0.5, 0.5, 0.5), (0.4, 0.2, 0.25), white, (0, 0, 20))


def mixed(scene, assets):
    """A bit of everything: a big dim light and a small bright one, glass, mirror, rough metal."""
    white = cornell_box(scene, light_power=20.0, light_size=1.2)
    area_light(scene, "Hot", (-0.6, -0.3, 1.6), 12.0, 0.08, disk=True)
    sphere(scene, "Glass", 0.3, (-0.5, -0.1, 0.3), glass("Glass", 1.5))
    box(scene, "Mirror", (0.7, 0.04, 1.1), (0.4, 0.75, 0.55), metal("Mirror", (0.9, 0.9, 0.9), 0.0), (0, 0, -20))
    sphere(scene, "Brass", 0.25, (0.45, -0.25, 0.25), metal("Brass", (0.9, 0.75, 0.4), 0.3))
    box(scene, "Crate", (0.35, 0.35, 0.35), (-0.2, 0.55, 0.175), white, (0, 0, 40))


def sky_world(scene, path):
    """An equirectangular sky that varies with azimuth only, bright towards +Y (the window).

    Azimuth only: Mitsuba and Blender place envmap texel rows half a texel apart, so variation with
    elevation would differ between them (testing/blender_scenes.py, docs/conventions.md).
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    width, height = 64, 32
    phi = (0.5 - (np.arange(width) + 0.5) / width) * 2 * np.pi  # Blender: u = 0.5 - atan2(y, x) / 2pi
    toward_y = np.clip(np.sin(phi), 0, None)
    rgba = np.ones((height, width, 4), np.float32)
    rgba[..., 0] = 0.2 + 3.0 * toward_y[None, :] ** 8
    rgba[..., 1] = 0.3 + 2.8 * toward_y[None, :] ** 8
    rgba[..., 2] = 0.6 + 2.0 * toward_y[None, :] ** 8
    environment_world(scene, write_image(path, rgba, "OPEN_EXR"))


SCENES = {
    "cornell_diffuse": cornell_diffuse,
    "mirror_glass_box": mirror_glass_box,
    "caustic_sphere": caustic_sphere,
    "water_pool": water_pool,
    "glass_torus": glass_torus,
    "door_gap": door_gap,
    "glossy_metals": glossy_metals,
    "window_envmap": window_envmap,
    "glass_enclosure": glass_enclosure,
    "mixed": mixed,
}


def build(name, resolution=DEFAULT_RESOLUTION, assets=HERE):
    """Reset Blender and build scene ``name``; files it needs (the sky map) go into ``assets``,
    which must be the folder the .blend is saved in (it refers to them by relative path)."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; known: {', '.join(SCENES)}")
    scene = new_scene(resolution)
    scene.name = name
    SCENES[name](scene, pathlib.Path(assets))
    return scene


def main(argv):
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help=f"scenes to build (default all: {', '.join(SCENES)})")
    parser.add_argument("--out", type=pathlib.Path, default=HERE, help="folder for the .blend files")
    parser.add_argument("--resolution", type=int, default=DEFAULT_RESOLUTION)
    args = parser.parse_args(argv)
    for name in args.names or SCENES:
        build(name, args.resolution, args.out)
        print(f"{save(args.out / f'{name}.blend')}", flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
