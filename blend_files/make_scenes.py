"""Build the ten training scenes of Auto-blend and save each as ``blend_files/<name>.blend``.

    python blend_files/make_scenes.py [--out DIR] [--resolution 64] [name ...]     (bpy module)
    blender -b --python-exit-code 1 --python blend_files/make_scenes.py -- [...]   (Blender)

Every scene is built procedurally here (a few thousand triangles at most) and uses only what the
exporter translates exactly (addon/core/SCENE_PACKAGE.md): Diffuse, Glossy (GGX) and Glass BSDFs,
area lights with Normalize on, a constant or azimuth-only environment world.  No point or spot
light appears next to a delta surface: a delta light seen through glass or a mirror (LS+DE with a
point light) is a path no path tracer can find, so the reference would lack light that SPPM shows.
Lights mix small bright ones (where photon mapping tends to win on caustics) and large ones (where
path tracing tends to win).  The module's building blocks are reused by ``random_scene.py``.
"""

import math
import pathlib
import sys

import bpy
import bmesh  # importable only once bpy is
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
DEFAULT_RESOLUTION = 64
SKY_FILE = "sky.exr"


# ---- building blocks --------------------------------------------------------------------------

def new_scene(resolution=DEFAULT_RESOLUTION):
    """An empty Cycles scene of ``resolution`` x ``resolution`` pixels (Blender reset to factory)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.render.resolution_x = scene.render.resolution_y = int(resolution)
    scene.render.resolution_percentage = 100
    return scene


def mesh_object(scene, name, vertices, faces, material, location=(0, 0, 0), rotation_deg=(0, 0, 0)):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, v)) for v in vertices], [], [tuple(map(int, f)) for f in faces])
    mesh.shade_flat()
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    obj.rotation_euler = [math.radians(a) for a in rotation_deg]
    scene.collection.objects.link(obj)
    return obj


def bsdf(name, idname, **inputs):
    """A material whose surface is one BSDF node with the given socket values (GGX if it has one)."""
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.clear()
    node = tree.nodes.new(idname)
    if "distribution" in node.bl_rna.properties:
        node.distribution = "GGX"
    for socket, value in inputs.items():
        node.inputs[socket].default_value = value
    tree.links.new(node.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


def diffuse(name, rgb):
    return bsdf(name, "ShaderNodeBsdfDiffuse", Color=(*rgb, 1.0))


def metal(name, rgb, roughness):
    return bsdf(name, "ShaderNodeBsdfGlossy", Color=(*rgb, 1.0), Roughness=float(roughness))


def glass(name, ior=1.5, rgb=(1.0, 1.0, 1.0)):
    return bsdf(name, "ShaderNodeBsdfGlass", Color=(*rgb, 1.0), IOR=float(ior), Roughness=0.0)


def world_color(scene, rgb):
    world = bpy.data.worlds.new("World")
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (*rgb, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
    scene.world = world


def camera(scene, location, rotation_deg, lens=35.0):
    obj = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    obj.data.lens = lens
    obj.location = location
    obj.rotation_euler = [math.radians(a) for a in rotation_deg]
    scene.collection.objects.link(obj)
    scene.camera = obj


def area_light(scene, name, location, power, size, rotation_deg=(0, 0, 0), color=(1, 1, 1), disk=False):
    """An area light emitting along its local -Z (down when not rotated)."""
    data = bpy.data.lights.new(name, "AREA")
    data.energy, data.color, data.size = float(power), color, float(size)
    data.shape = "DISK" if disk else "SQUARE"
    obj = bpy.data.objects.new(name, data)
    obj.location = location
    obj.rotation_euler = [math.radians(a) for a in rotation_deg]
    obj.visible_camera = True  # Mitsuba always shows emitters to the camera
    scene.collection.objects.link(obj)


def box(scene, name, size, location, material, rotation_deg=(0, 0, 0)):
    sx, sy, sz = (s / 2 for s in size)
    vertices = [(x, y, z) for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return mesh_object(scene, name, vertices, faces, material, location, rotation_deg)


def sphere(scene, name, radius, location, material, subdivisions=3, inward=False):
    """A flat-shaded icosphere; ``inward`` flips its faces (the inner wall of a hollow shell)."""
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=subdivisions, radius=radius)
    if inward:
        bmesh.ops.reverse_faces(bm, faces=bm.faces)
    vertices = [v.co[:] for v in bm.verts]
    faces = [[v.index for v in f.verts] for f in bm.faces]
    bm.free()
    return mesh_object(scene, name, vertices, faces, material, location)


def torus(scene, name, major, minor, location, material, rotation_deg=(0, 0, 0), segments=(32, 12)):
    u = np.linspace(0, 2 * np.pi, segments[0], endpoint=False)[:, None]
    v = np.linspace(0, 2 * np.pi, segments[1], endpoint=False)[None, :]
    ring = major + minor * np.cos(v)
    points = np.stack(np.broadcast_arrays(ring * np.cos(u), ring * np.sin(u), minor * np.sin(v)), -1)
    n, m = segments
    faces = [(i * m + j, ((i + 1) % n) * m + j, ((i + 1) % n) * m + (j + 1) % m, i * m + (j + 1) % m)
             for i in range(n) for j in range(m)]
    return mesh_object(scene, name, points.reshape(-1, 3), faces, material, location, rotation_deg)


def heightfield(scene, name, size, cells, height, location, material):
    """A square sheet of ``cells`` x ``cells`` quads displaced by ``height(x, y)`` (faces up)."""
    xs = np.linspace(-size / 2, size / 2, cells + 1)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    vertices = np.stack([x, y, height(x, y)], -1).reshape(-1, 3)
    k = cells + 1
    faces = [(i * k + j, (i + 1) * k + j, (i + 1) * k + j + 1, i * k + j + 1)
             for i in range(cells) for j in range(cells)]
    return mesh_object(scene, name, vertices, faces, material, location)


def room(scene, name, size, materials, omit=("front",)):
    """An axis-aligned box, floor at z = 0, centred on x = y = 0, without the faces in ``omit``;
    ``materials`` maps each face kept (floor, ceiling, back +y, left -x, right +x, front -y)."""
    sx, sy, sz = size[0] / 2, size[1] / 2, size[2]
    vertices = [(-sx, -sy, 0), (sx, -sy, 0), (sx, sy, 0), (-sx, sy, 0),
                (-sx, -sy, sz), (sx, -sy, sz), (sx, sy, sz), (-sx, sy, sz)]
    faces = {"floor": (0, 1, 2, 3), "ceiling": (4, 7, 6, 5), "back": (3, 2, 6, 7),
             "left": (0, 3, 7, 4), "right": (1, 5, 6, 2), "front": (0, 4, 5, 1)}
    faces = {face: corners for face, corners in faces.items() if face not in omit}
    slots = list(dict.fromkeys(materials[face] for face in faces))
    obj = mesh_object(scene, name, vertices, list(faces.values()), slots[0])
    for material in slots[1:]:
        obj.data.materials.append(material)
    obj.data.polygons.foreach_set("material_index", [slots.index(materials[face]) for face in faces])
    return obj


def cornell_box(scene, light_power=None, light_size=0.5):
    """The 2 x 2 x 2 open-front Cornell box seen from the front; returns its white material."""
    white, red, green = diffuse("White", (0.8, 0.8, 0.8)), diffuse("Red", (0.8, 0.1, 0.1)), diffuse("Green", (0.1, 0.7, 0.1))
    room(scene, "Walls", (2, 2, 2), {"floor": white, "ceiling": white, "back": white, "left": red, "right": green})
    camera(scene, (0, -3.6, 1.0), (90, 0, 0))
    if light_power:
        area_light(scene, "Key", (0, 0, 1.98), light_power, light_size)
    world_color(scene, (0.02, 0.025, 0.03))
    return white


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
    elevation would differ between them (tests/blender_scenes.py, docs/conventions.md).
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    width, height = 64, 32
    image = bpy.data.images.new("sky", width, height, alpha=False, float_buffer=True)
    phi = (0.5 - (np.arange(width) + 0.5) / width) * 2 * np.pi  # Blender: u = 0.5 - atan2(y, x) / 2pi
    toward_y = np.clip(np.sin(phi), 0, None)
    rgba = np.ones((height, width, 4), np.float32)
    rgba[..., 0] = 0.2 + 3.0 * toward_y[None, :] ** 8
    rgba[..., 1] = 0.3 + 2.8 * toward_y[None, :] ** 8
    rgba[..., 2] = 0.6 + 2.0 * toward_y[None, :] ** 8
    image.pixels.foreach_set(rgba.ravel())
    image.filepath_raw = str(path)
    image.file_format = "OPEN_EXR"
    image.save()
    bpy.data.images.remove(image)
    world = bpy.data.worlds.new("Sky")
    environment = world.node_tree.nodes.new("ShaderNodeTexEnvironment")
    environment.image = bpy.data.images.load(str(path))
    environment.image.colorspace_settings.name = "Linear Rec.709"
    world.node_tree.links.new(environment.outputs["Color"], world.node_tree.nodes["Background"].inputs["Color"])
    scene.world = world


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


def save(path):
    """Save the open file compressed, with paths relative to it (the sky map is found beside it)."""
    path = pathlib.Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True, relative_remap=True)
    return path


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
