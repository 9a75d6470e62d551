"""Procedural random training scenes: geometry, materials, lights and camera drawn from one seed.

    python -m blend_files.random_scene --seed 7 [--out DIR] [--resolution 64] [--count 1] [--hard] [--varied]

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

``varied=True`` (the training set's random scenes, ``training_scene``) draws from a second stream of
the seed, so the plain and hard draws stay as they were, each of ``VARIED_FEATURES`` by its own
chance: Principled BSDFs on some objects (metal, dielectric specular over a diffuse base, Oren-Nayar
diffuse; the ranges ``addon/export/materials.py`` exports), a sphere light (a point light of radius
> 0, Soft Falloff off: exported exactly), the bundled sky map as the world, a window in the back
wall (a sky outside, glazed half of the time), the material board's materials as Blender creates
them (``material_board.BOARDS`` and ``NODE_BOARDS``, Multiscatter GGX), a spot, rectangle or
ellipse light, the sun through the window, and depth of field.  Sphere lights are shrunk clear of
the geometry (``clear_sphere_lights``).
"""

import pathlib
import sys

import bpy
import numpy as np

from blend_files import feature_board as features
from blend_files import material_board as boards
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


def principled_objects(scene, rng, room, wall):
    """About half of the objects get a Principled BSDF: metal, dielectric specular or Oren-Nayar."""
    for obj in [o for o in scene.objects if o.name.startswith("Obj")]:
        if rng.random() < 0.5:
            obj.data.materials[0] = random_principled(rng, f"{obj.name}Principled")


def random_principled(rng, name):
    """A Principled BSDF the exporter takes: roughness 0.1-0.7 (a smooth layer over a diffuse base
    is refused, SPPM cannot gather it), IOR 1.3-1.8, no transmission, coat or sheen."""
    color = (*rng.uniform(0.2, 0.9, 3), 1.0)
    kind = rng.choice(["metal", "specular", "oren_nayar"])
    if kind == "metal":
        return blocks.principled(name, **{"Base Color": color, "Metallic": 1.0, "Roughness": rng.uniform(0.1, 0.7)})
    if kind == "specular":
        return blocks.principled(name, **{"Base Color": color, "Roughness": rng.uniform(0.1, 0.7),
                                          "IOR": rng.uniform(1.3, 1.8), "Specular IOR Level": rng.uniform(0.2, 1.0)})
    return blocks.principled(name, **{"Base Color": color, "Specular IOR Level": 0.0,
                                      "Diffuse Roughness": rng.uniform(0.2, 1.0)})


def sphere_light(scene, rng, room, wall):
    """A point light of radius 2-15 cm high in the room, Soft Falloff off (a sphere light exactly)."""
    width, depth, height = room
    light = blocks.light(scene, "POINT", "SphereLight", (rng.uniform(-0.3, 0.3) * width, rng.uniform(-0.3, 0.3) * depth,
                                                         rng.uniform(0.8, 0.9) * height),
                         rng.uniform(20, 100), shadow_soft_size=rng.uniform(0.02, 0.15))
    light.data.use_soft_falloff = False


def sky(scene, rng, room, wall):
    """The bundled equirectangular sky as the world, at a random strength (0.3-2)."""
    world = blocks.environment_world(scene, HERE / SKY_FILE)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = rng.uniform(0.3, 2.0)
    # Cycles rebuilds its 1024^2 importance map for every render: 3-6 s of a 0.25 s render here.
    # The map is 64x32, so 64 loses nothing; sampling only, the image's expectation is the same.
    world.cycles.sampling_method = "MANUAL"
    world.cycles.sample_map_resolution = 64


def window(scene, rng, room, wall):
    """A back wall around a window (open, or glazed half of the time); ``build`` puts the sky outside."""
    width, depth, height = room
    w, h = rng.uniform(0.3, 0.6) * width, rng.uniform(0.25, 0.5) * height
    x, z = rng.uniform(-0.5, 0.5) * (width - w), rng.uniform(0.35, 0.6) * height
    y, t = depth / 2, 0.05
    left, right, bottom, top = x - w / 2, x + w / 2, z - h / 2, z + h / 2
    for name, (x0, x1, z0, z1) in (("Sill", (-width / 2, width / 2, 0, bottom)),
                                   ("Lintel", (-width / 2, width / 2, top, height)),
                                   ("PierL", (-width / 2, left, bottom, top)), ("PierR", (right, width / 2, bottom, top))):
        blocks.box(scene, f"Window{name}", (x1 - x0, t, z1 - z0), ((x0 + x1) / 2, y + t / 2, (z0 + z1) / 2), wall)
    if rng.random() < 0.5:
        blocks.box(scene, "WindowPane", (w, 0.01, h), (x, y + t / 2, z), blocks.glass("WindowGlass", 1.5))


def board_materials(scene, rng, room, wall):
    """About half of the objects wear a material of the material board as Blender creates it
    (``material_board.BOARDS`` and ``NODE_BOARDS``: the default Principled BSDF, coat, Principled
    glass, partial transmission, alpha, emission, Glass and Glossy nodes, Multiscatter GGX), with
    a drawn colour and, where it has one, a drawn roughness (0.1-0.7)."""
    names = [*boards.BOARDS, *boards.NODE_BOARDS]
    for obj in [o for o in scene.objects if o.name.startswith("Obj")]:
        if rng.random() < 0.5:
            name = str(rng.choice(names))
            inputs = boards.BOARDS[name] if name in boards.BOARDS else boards.NODE_BOARDS[name][1]
            colour = "Base Color" if name in boards.BOARDS else "Color"
            changes = {colour: (*rng.uniform(0.2, 0.9, 3), 1.0)}
            if inputs.get("Roughness", 0.0) > 0.0:
                changes["Roughness"] = rng.uniform(0.1, 0.7)
            obj.data.materials[0] = boards.board_material(name, **changes)


def light_kinds(scene, rng, room, wall):
    """One more ceiling light of a kind the plain scene has not: a spot (radius, cone and blend
    drawn, Soft Falloff off), a rectangle or an ellipse area light (``feature_board.LIGHTS``)."""
    width, depth, height = room
    feature, kind, _, fields = [entry for entry in features.LIGHTS
                                if entry[0] in ("spot_sphere", "area_rectangle", "area_ellipse")][rng.integers(3)]
    fields = dict(fields)
    if kind == "SPOT":
        fields.update(shadow_soft_size=rng.uniform(0.02, 0.1), spot_size=np.radians(rng.uniform(30, 120)),
                      spot_blend=rng.uniform(0.0, 1.0))
    else:
        fields.update(size=rng.uniform(0.2, 0.6), size_y=rng.uniform(0.1, 0.4))
    blocks.light(scene, kind, f"Extra_{feature}", (rng.uniform(-0.3, 0.3) * width, rng.uniform(-0.3, 0.3) * depth,
                                                   height - 0.15), rng.uniform(15, 60),
                 rotation_deg=(rng.uniform(-25, 25), rng.uniform(-25, 25), 0), **fields)


def sun(scene, rng, room, wall):
    """A sun (angle 0.5-10 deg, 1-4 W/m^2) shining in through the window, 20-60 deg above the horizon
    (drawn only with a window: the room is closed but for it and the camera's open front)."""
    elevation = rng.uniform(20, 60)
    # A sun shines along its local -Z; tilted by -(90 - elevation) deg about X it shines along -y
    # and down, into the room through the back wall's window.
    blocks.light(scene, "SUN", "Sun", (0, room[1], room[2]), rng.uniform(1, 4),
                 rotation_deg=(elevation - 90, 0, rng.uniform(-30, 30)), angle=np.radians(rng.uniform(0.5, 10)))


def depth_of_field(scene, rng, room, wall):
    """Depth of field focused on one of the objects, f/1.4-f/8 in the room's units (the f-number is
    divided by the scene's scale, so a 2 mm room is as sharp as a 2 m one)."""
    dof = scene.camera.data.dof
    dof.use_dof = True
    dof.focus_object = rng.choice(sorted((o for o in scene.objects if o.name.startswith("Obj")), key=lambda o: o.name))
    dof.aperture_fstop = float(np.exp(rng.uniform(np.log(1.4), np.log(8.0)))) / scene.get(SCALE, 1.0)


# Seeds of the second stream: (seed, VARIED_STREAM), independent of the plain scene's stream.
VARIED_STREAM = 1
VARIED_FEATURES = {f.__name__: f for f in (principled_objects, sphere_light, sky, window, board_materials,
                                           light_kinds, sun, depth_of_field)}
VARIED_CHANCES = {"principled_objects": 0.6, "sphere_light": 0.4, "sky": 0.25, "window": 0.3,
                  "board_materials": 0.5, "light_kinds": 0.5, "sun": 0.5, "depth_of_field": 0.3}
SCALE = "autoblend_scale"
SKY_FILE = "sky.exr"


def _floor_spot(rng, room):
    return rng.uniform(-0.3, 0.3) * room[0], rng.uniform(-0.3, 0.3) * room[1]


def add_hard_features(scene, rng, room):
    """One to three ``HARD_FEATURES``, lights' camera visibility, and a scale of 1e-3, 1 or 1e3 (returned)."""
    names = rng.choice(list(HARD_FEATURES), size=int(rng.integers(1, 4)), replace=False)
    for name in names:
        HARD_FEATURES[name](scene, rng, room)
    for obj in scene.objects:
        if obj.type == "LIGHT":
            obj.visible_camera = bool(rng.integers(2))
    scale = float(rng.choice([1e-3, 1.0, 1.0, 1e3]))
    rescale(scene, scale)
    scene[SCALE] = scale
    scene["autoblend_hard"] = ",".join(names) + ("" if scale == 1.0 else f",scale {scale:g}")
    return scale


def rescale(scene, s, objects=None):
    """Scale every length of ``objects`` (default: the scene's) by ``s`` and every light's power but
    the sun's by ``s**2``: the same image."""
    if s == 1.0:
        return
    for obj in scene.objects if objects is None else objects:
        obj.location = obj.location * s
        if obj.type == "CAMERA":
            obj.data.clip_start *= s
            obj.data.clip_end *= s
        else:
            obj.scale = obj.scale * s
        if obj.type == "LIGHT" and obj.data.type != "SUN":  # a sun's strength is irradiance, whatever the scale
            obj.data.energy *= s * s
            if obj.data.type in ("POINT", "SPOT"):  # their radius ignores the object's scale
                obj.data.shadow_soft_size *= s


def clear_sphere_lights(scene):
    """Shrink every sphere light (a point or spot light of radius > 0) to at most half its distance
    from the nearest surface: Cycles lights what lies inside a sphere light, and the exporter refuses
    one that reaches into geometry (a tall box or glass pane under a sphere light did)."""
    bpy.context.view_layer.update()
    meshes = [obj for obj in scene.objects if obj.type == "MESH"]
    for light in (obj for obj in scene.objects if obj.type == "LIGHT" and obj.data.type in ("POINT", "SPOT")):
        centre = light.matrix_world.translation
        nearest = min(((obj.matrix_world @ obj.closest_point_on_mesh(obj.matrix_world.inverted() @ centre)[1])
                       - centre).length for obj in meshes)
        light.data.shadow_soft_size = min(light.data.shadow_soft_size, nearest / 2.0)


def build(seed, resolution=blocks.DEFAULT_RESOLUTION, hard=False, varied=False):
    """Reset Blender and build the random scene of ``seed`` (with ``HARD_FEATURES`` when ``hard``,
    ``VARIED_FEATURES`` when ``varied``); returns the scene.  ``scene["autoblend_hard"]`` and
    ``scene["autoblend_varied"]`` name what they added."""
    rng = np.random.default_rng(seed)
    extra = np.random.default_rng([seed, VARIED_STREAM])
    chosen = [name for name, chance in VARIED_CHANCES.items() if extra.random() < chance] if varied else []
    if "sun" in chosen and "window" not in chosen:  # the sun shines in by the window only
        chosen.remove("sun")
    if "window" in chosen and "sky" not in chosen:  # a window needs a sky outside it
        chosen.insert(chosen.index("window"), "sky")
    scene = blocks.new_scene(resolution)
    scene.name = f"random_{seed}"
    width, depth, height = rng.uniform(1.6, 3.0), rng.uniform(1.6, 3.0), rng.uniform(1.6, 2.6)
    walls = {face: blocks.diffuse(f"Wall_{face}", tuple(rng.uniform(0.1, 0.85, 3)))
             for face in ("floor", "ceiling", "back", "left", "right")}
    # The window replaces the back wall; its colour is still drawn, so the draws after it stay.
    blocks.room(scene, "Room", (width, depth, height), walls, omit=("front", "back") if "window" in chosen else ("front",))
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
    scale = add_hard_features(scene, rng, (width, depth, height)) if hard else 1.0
    plain = set(scene.objects)
    for name in chosen:
        VARIED_FEATURES[name](scene, extra, (width, depth, height), walls["back"])
    # The varied features are drawn after the hard ones (so the hard draws stay as they were) but in
    # the room's size before its scale: scale them too.  Unscaled, a 13 cm sphere light engulfed a 2 mm
    # room (seed 5153: Cycles 0.33x Mitsuba in 21% of the image).
    rescale(scene, scale, [obj for obj in scene.objects if obj not in plain])
    clear_sphere_lights(scene)
    if varied:
        scene["autoblend_varied"] = ",".join(chosen)
    return scene


def training_scene(seed, resolution=blocks.DEFAULT_RESOLUTION):
    """The training set's random scene of ``seed``: hard and varied (water, glass enclosures,
    mirrors, Principled materials, sphere lights, sky, windows)."""
    return build(seed, resolution, hard=True, varied=True)


def main(argv):
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the first scene")
    parser.add_argument("--count", type=int, default=1, help="number of scenes (seeds seed, seed+1, ...)")
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "random")
    parser.add_argument("--resolution", type=int, default=blocks.DEFAULT_RESOLUTION)
    parser.add_argument("--hard", action="store_true", help="add the agreement fuzzing's hard features")
    parser.add_argument("--varied", action="store_true", help="add Principled materials, sphere lights, sky, windows")
    args = parser.parse_args(argv)
    for seed in range(args.seed, args.seed + args.count):
        build(seed, args.resolution, args.hard, args.varied)
        print(blocks.save(args.out / f"random_{seed}.blend"), flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
