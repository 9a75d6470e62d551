"""Blender scene building blocks (bpy): meshes, materials, lights, camera, world, rooms.

``blend_files/make_scenes.py`` (the bundled scenes), ``blend_files/random_scene.py`` (random and
fuzzing scenes) and ``testing/blender_scenes.py`` (the tests' small scenes) all build with these.
"""

import math
import pathlib

import bpy
import bmesh  # importable only once bpy is
import numpy as np

DEFAULT_RESOLUTION = 64


def new_scene(resolution=DEFAULT_RESOLUTION):
    """An empty Cycles scene of ``resolution`` x ``resolution`` pixels (Blender reset to factory)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.render.resolution_x = scene.render.resolution_y = int(resolution)
    scene.render.resolution_percentage = 100
    return scene


def factory_startup(width=48, height=27):
    """Blender's factory startup scene (cube, default material, point light, camera) as it comes,
    at ``width`` x ``height`` pixels (48 x 27 keeps its 16:9)."""
    bpy.ops.wm.read_factory_settings(use_empty=False)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = width, height, 100
    return scene


def mesh_object(scene, name, vertices, faces, material=None, location=(0, 0, 0), rotation_deg=(0, 0, 0),
                smooth=False):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, v)) for v in vertices], [], [tuple(map(int, f)) for f in faces])
    mesh.shade_smooth() if smooth else mesh.shade_flat()
    if material is not None:
        mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    obj.rotation_euler = [math.radians(a) for a in rotation_deg]
    scene.collection.objects.link(obj)
    return obj


def bsdf_material(name, idname, **inputs):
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
    return bsdf_material(name, "ShaderNodeBsdfDiffuse", Color=(*rgb, 1.0))


def metal(name, rgb, roughness):
    return bsdf_material(name, "ShaderNodeBsdfGlossy", Color=(*rgb, 1.0), Roughness=float(roughness))


def glass(name, ior=1.5, rgb=(1.0, 1.0, 1.0)):
    return bsdf_material(name, "ShaderNodeBsdfGlass", Color=(*rgb, 1.0), IOR=float(ior), Roughness=0.0)


def principled(name, **inputs):
    """A new material with Blender's own Principled BSDF node (its defaults, Multiscatter GGX
    included), with the given socket values."""
    material = bpy.data.materials.new(name)
    node = next(n for n in material.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    for socket, value in inputs.items():
        node.inputs[socket].default_value = value
    return material


def world_color(scene, rgb, strength=1.0):
    world = bpy.data.worlds.new("World")
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (*rgb, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = strength
    scene.world = world
    return world


def camera(scene, location, rotation_deg, lens=35.0):
    obj = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    obj.data.lens = lens
    obj.location = location
    obj.rotation_euler = [math.radians(a) for a in rotation_deg]
    scene.collection.objects.link(obj)
    scene.camera = obj
    return obj


def light(scene, kind, name, location, power, rotation_deg=(0, 0, 0), color=(1, 1, 1), visible_camera=True,
          **props):
    """A light of ``kind`` ("AREA", "POINT", "SPOT", "SUN"); ``props`` set its other data fields.
    Blender's ``visible_camera`` default is False; the scenes show their lights unless told
    otherwise (Mitsuba always shows emitters to the camera)."""
    data = bpy.data.lights.new(name, kind)
    data.energy, data.color = float(power), color
    for key, value in props.items():
        setattr(data, key, value)
    obj = bpy.data.objects.new(name, data)
    obj.location = location
    obj.rotation_euler = [math.radians(a) for a in rotation_deg]
    obj.visible_camera = visible_camera
    scene.collection.objects.link(obj)
    return obj


def area_light(scene, name, location, power, size, rotation_deg=(0, 0, 0), color=(1, 1, 1), disk=False):
    """An area light emitting along its local -Z (down when not rotated)."""
    return light(scene, "AREA", name, location, power, rotation_deg, color, size=float(size),
                 shape="DISK" if disk else "SQUARE")


def box(scene, name, size, location, material, rotation_deg=(0, 0, 0)):
    sx, sy, sz = (s / 2 for s in size)
    vertices = [(x, y, z) for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return mesh_object(scene, name, vertices, faces, material, location, rotation_deg)


def sphere(scene, name, radius, location, material, subdivisions=3, inward=False, smooth=False):
    """An icosphere, flat-shaded unless ``smooth``; ``inward`` flips its faces (the inner wall of a
    hollow shell)."""
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=subdivisions, radius=radius)
    if inward:
        bmesh.ops.reverse_faces(bm, faces=bm.faces)
    vertices = [v.co[:] for v in bm.verts]
    faces = [[v.index for v in f.verts] for f in bm.faces]
    bm.free()
    return mesh_object(scene, name, vertices, faces, material, location, smooth=smooth)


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


def write_image(path, rgba, file_format):
    """Save (H, W, 4) pixels in Blender's row order (bottom row first) to ``path``: "PNG" (8-bit,
    sRGB) or "OPEN_EXR" (float)."""
    height, width = rgba.shape[:2]
    image = bpy.data.images.new(pathlib.Path(path).stem, width, height, alpha=False,
                                float_buffer=file_format == "OPEN_EXR")
    image.pixels.foreach_set(np.asarray(rgba, np.float32).ravel())
    image.filepath_raw = str(path)
    image.file_format = file_format
    image.save()
    bpy.data.images.remove(image)
    return path


def write_data_exr(path, rgba):
    """A float EXR of the (H, W, 4) ``rgba`` as stored, in Blender's row order (bottom row first),
    tagged Non-Color (``write_image`` would encode a float image as sRGB)."""
    rgba = np.asarray(rgba, np.float32)
    image = bpy.data.images.new(pathlib.Path(path).stem, rgba.shape[1], rgba.shape[0], alpha=False, float_buffer=True)
    image.colorspace_settings.name = "Non-Color"
    image.pixels.foreach_set(rgba.ravel())
    image.filepath_raw, image.file_format = str(path), "OPEN_EXR"
    image.save()
    bpy.data.images.remove(image)
    return path


def environment_world(scene, path, name="Sky"):
    """A world lit by the linear equirectangular map at ``path``."""
    world = bpy.data.worlds.new(name)
    environment = world.node_tree.nodes.new("ShaderNodeTexEnvironment")
    environment.image = bpy.data.images.load(str(path))
    environment.image.colorspace_settings.name = "Linear Rec.709"
    world.node_tree.links.new(environment.outputs["Color"], world.node_tree.nodes["Background"].inputs["Color"])
    scene.world = world
    return world


def save(path):
    """Save the open file compressed, with paths relative to it (a sky map is found beside it)."""
    path = pathlib.Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True, relative_remap=True)
    return path
