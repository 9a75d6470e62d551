"""Tiny test scene packages built in Python with ``addon.core.scene_package``.

Every builder returns ``(ScenePackage, meshes)`` or ``(ScenePackage, meshes, textures)`` with
``textures`` mapping package paths to H x W x 3 float images; ``write(folder, builder, **options)`` writes
one to disk and returns its folder.  The scenes live in a unit-ish box around the origin (camera on +Z
looking down -Z, Blender's convention) and take ``scale`` (multiplies every length: the image
must not change with area lights) and ``power`` (multiplies every emitter: the image scales
linearly) so that stiff cases are one keyword away:

- ``cornell``: five diffuse walls, a ceiling area light object (null-BSDF rectangle).
- ``glass_caustic``: the Cornell box, a glass sphere and a small, bright light: an LSSDE caustic.
- ``mirror_wall``: a small light over a floor mirror: the back wall gets LSDE beside LDE light.
- ``enclosed_emitter``: an emissive sphere inside a hollow glass shell: every path starts L S S.
- ``rough_metal``: GGX conductors with a roughness per object (``roughness=``) under a point light.
- ``two_lights``: the Cornell box lit by a large dim ceiling light and a small light of ~6x its
  power and ~400x its radiance, turned away from the camera (no directly seen speck).
- ``sky_room``: a room lit only by a rotated environment map (a sun lobe + sky) through a glazed
  window (``window=False``: through the open top and side instead).
- ``empty``: no shapes, no lights.   ``black``: walls but no light at all.
"""

import pathlib
import tempfile

import numpy as np

from addon.core import scene_package as sp
from trainer.data.exr import write_exr

WHITE = (0.75, 0.75, 0.75)
RED = (0.7, 0.1, 0.1)
GREEN = (0.1, 0.6, 0.1)
CEILING_LIGHT_DOWN = ((1, 0, 0, 0), (0, 0, 1, 0.999), (0, -1, 0, 0), (0, 0, 0, 1))


# ---------------------------------------------------------------------------------------------
# Mesh helpers
# ---------------------------------------------------------------------------------------------
def quad(center, u, v):
    """Parallelogram center +- u +- v as two triangles."""
    c, u, v = (np.asarray(a, dtype=np.float64) for a in (center, u, v))
    positions = np.array([c - u - v, c + u - v, c + u + v, c - u + v])
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    return sp.MeshData(positions, np.array([[0, 1, 2], [0, 2, 3]]), uvs=uvs)


def sphere(center, radius, subdivisions=2):
    """Flat-shaded icosphere (outward winding)."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    verts = list(v / np.linalg.norm(v, axis=1, keepdims=True))
    for _ in range(subdivisions):
        cache, faces = {}, []
        for tri in f:
            mids = []
            for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                key = (min(a, b), max(a, b))
                if key not in cache:
                    m = verts[a] + verts[b]
                    verts.append(m / np.linalg.norm(m))
                    cache[key] = len(verts) - 1
                mids.append(cache[key])
            a, b, c = tri
            faces += [[a, mids[0], mids[2]], [b, mids[1], mids[0]], [c, mids[2], mids[1]], mids]
        f = np.array(faces)
    return sp.MeshData(np.asarray(verts) * radius + np.asarray(center, float), f)


def translate(x, y, z):
    return ((1, 0, 0, x), (0, 1, 0, y), (0, 0, 1, z), (0, 0, 0, 1))


def camera(res=32, z=3.6, fov=40.0, to_world=None):
    return sp.Camera(to_world or translate(0, 0, z), fov, (res, res), "larger", 0.01, 100.0)


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------
def _box_walls(materials, shapes, meshes, open_front=True):
    materials.setdefault("White", sp.Material("diffuse", WHITE))
    materials.setdefault("Red", sp.Material("diffuse", RED))
    materials.setdefault("Green", sp.Material("diffuse", GREEN))
    walls = {
        "Floor": ((0, -1, 0), (1, 0, 0), (0, 0, 1), "White"),
        "Ceiling": ((0, 1, 0), (1, 0, 0), (0, 0, 1), "White"),
        "Back": ((0, 0, -1), (1, 0, 0), (0, 1, 0), "White"),
        "Left": ((-1, 0, 0), (0, 0, 1), (0, 1, 0), "Red"),
        "Right": ((1, 0, 0), (0, 0, 1), (0, 1, 0), "Green"),
    }
    for name, (c, u, v, mat) in walls.items():
        meshes[name] = quad(c, u, v)
        shapes.append(sp.Shape(name, sp.mesh_path(name), mat))


def cornell(res=32, light_size=0.5, radiance=None, max_path_length=8):
    """Five walls and a ceiling rectangle light of edge ``light_size`` (power kept constant)."""
    materials, shapes, meshes = {}, [], {}
    _box_walls(materials, shapes, meshes)
    radiance = radiance or tuple(c * (0.5 / light_size) ** 2 for c in (12.0, 10.0, 8.0))
    light = sp.Light("area", "Key", to_world=CEILING_LIGHT_DOWN, shape="rectangle",
                     size=(light_size, light_size), radiance=radiance)
    return sp.ScenePackage(camera(res), materials, shapes, [light], None, max_path_length), meshes


def glass_caustic(res=32, light_size=0.2, ior=1.5, roughness=0.0, max_path_length=8):
    """Cornell box + glass sphere under a small bright light: the floor shows an LSSDE caustic."""
    package, meshes = cornell(res, light_size, max_path_length=max_path_length)
    package.materials["Glass"] = sp.Material("dielectric", (1, 1, 1), roughness=roughness, ior=ior)
    meshes["Ball"] = sphere((0.0, -0.45, 0.1), 0.45)
    package.shapes.append(sp.Shape("Ball", sp.mesh_path("Ball"), "Glass"))
    return package, meshes


def mirror_wall(res=32, roughness=0.0, max_path_length=6):
    """A small light over a floor mirror: the back wall gets LSDE light beside its LDE light."""
    materials = {"White": sp.Material("diffuse", WHITE),
                 "Mirror": sp.Material("conductor", (0.95, 0.95, 0.95), roughness=roughness)}
    meshes = {"Back": quad((0, 0, -1), (1.2, 0, 0), (0, 1.2, 0)),
              "Mirror": quad((0, -1, 0), (0.8, 0, 0), (0, 0, 0.8))}
    shapes = [sp.Shape("Back", sp.mesh_path("Back"), "White"),
              sp.Shape("Mirror", sp.mesh_path("Mirror"), "Mirror")]
    down = ((1, 0, 0, 0), (0, 0, 1, 0.6), (0, -1, 0, 0.4), (0, 0, 0, 1))
    light = sp.Light("area", "Disk", to_world=down, shape="disk", size=(0.3,),
                     radiance=(40.0, 40.0, 40.0))
    return sp.ScenePackage(camera(res), materials, shapes, [light], None, max_path_length), meshes


def enclosed_emitter(res=32, max_path_length=8):
    """An emissive core inside a hollow glass shell in a box: light leaves through L S S."""
    materials, shapes, meshes = {}, [], {}
    _box_walls(materials, shapes, meshes)
    materials["Core"] = sp.Material("emission", radiance=(6.0, 6.0, 6.0))
    materials["Glass"] = sp.Material("dielectric", (1, 1, 1), ior=1.5)
    meshes["Core"] = sphere((0, -0.3, 0), 0.2, 1)
    meshes["Shell"] = sphere((0, -0.3, 0), 0.45, 2)
    inner = sphere((0, -0.3, 0), 0.4, 2)
    meshes["ShellInner"] = sp.MeshData(inner.positions, inner.faces[:, ::-1])  # faces the core
    shapes += [sp.Shape(n, sp.mesh_path(n), "Glass" if "Shell" in n else n)
               for n in ("Core", "Shell", "ShellInner")]
    return sp.ScenePackage(camera(res), materials, shapes, [], None, max_path_length), meshes


def rough_metal(res=32, roughness=0.3, max_path_length=6):
    """A GGX metal floor and back wall lit by a point light and a grey world."""
    materials = {"Metal": sp.Material("conductor", (0.9, 0.7, 0.5), roughness=roughness),
                 "White": sp.Material("diffuse", WHITE)}
    meshes = {"Floor": quad((0, -1, 0), (1.5, 0, 0), (0, 0, 1.5)),
              "Back": quad((0, 0, -1), (1.5, 0, 0), (0, 1.5, 0))}
    shapes = [sp.Shape("Floor", sp.mesh_path("Floor"), "Metal"),
              sp.Shape("Back", sp.mesh_path("Back"), "White")]
    light = sp.Light("point", "Bulb", position=(0.3, 0.5, 0.2), intensity=(3.0, 3.0, 3.0))
    world = sp.World("constant", radiance=(0.1, 0.1, 0.1))
    return sp.ScenePackage(camera(res), materials, shapes, [light], world, max_path_length), meshes


def two_lights(res=32, max_path_length=8):
    """The Cornell box under a large dim light and a small bright one facing the back wall."""
    package, meshes = cornell(res, light_size=0.8, radiance=(2.0, 2.0, 2.0),
                              max_path_length=max_path_length)
    facing_back = ((1, 0, 0, 0.3), (0, 1, 0, 0.55), (0, 0, 1, 0.4), (0, 0, 0, 1))  # emits along -Z
    package.lights.append(sp.Light("area", "Spot", to_world=facing_back, shape="rectangle",
                                   size=(0.1, 0.1), radiance=(900.0, 800.0, 700.0)))
    return package, meshes


# The training scenes' Blender orientation: the map's local +Y (Mitsuba's up) is the world's +Z.
BLENDER_ENVMAP = ((0, 0, 1, 0), (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 0, 1))


def sky_texture(to_world, sun=(-0.8, 0.5, 0.3), height=16):
    """Equirectangular sky (2H x H): 0.3 + a lobe 40 cos^16 around the world direction ``sun``.

    Texel directions follow Mitsuba's envmap convention (``v`` = polar angle from local +Y) turned
    by ``to_world``, so that the lobe shines from ``sun`` whatever the rotation."""
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(2 * height) + 0.5) / (2 * height)
    theta, phi = np.meshgrid(v * np.pi, u * 2 * np.pi, indexing="ij")
    local = np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], -1)
    world = local @ np.asarray(to_world, float)[:3, :3].T
    s = np.asarray(sun, float) / np.linalg.norm(sun)
    lum = 0.3 + 40.0 * np.maximum(world @ s, 0.0) ** 16
    return np.repeat(lum[..., None], 3, -1) * np.array([1.0, 0.9, 0.8])


def sky_room(res=32, window=True, max_path_length=8):
    """A closed room seen from inside, lit by the sky through a glass pane in its left wall;
    ``window=False`` leaves the ceiling and the left wall out (the sky lights the room directly)."""
    materials = {"White": sp.Material("diffuse", WHITE), "Floor": sp.Material("diffuse", RED),
                 "Glass": sp.Material("dielectric", (1, 1, 1), ior=1.5)}
    walls = {"Floor": ((0, -1, 0), (1, 0, 0), (0, 0, 1)), "Back": ((0, 0, -1), (1, 0, 0), (0, 1, 0)),
             "Right": ((1, 0, 0), (0, 0, 1), (0, 1, 0)), "Front": ((0, 0, 1), (1, 0, 0), (0, 1, 0))}
    if window:
        walls["Ceiling"] = ((0, 1, 0), (1, 0, 0), (0, 0, 1))
        # the left wall around an opening y in [-0.3, 0.5], z in [-0.6, 0.2]
        walls.update({"LeftLow": ((-1, -0.65, 0), (0, 0, 1), (0, 0.35, 0)),
                      "LeftHigh": ((-1, 0.75, 0), (0, 0, 1), (0, 0.25, 0)),
                      "LeftBack": ((-1, 0.1, -0.8), (0, 0, 0.2), (0, 0.4, 0)),
                      "LeftFront": ((-1, 0.1, 0.6), (0, 0, 0.4), (0, 0.4, 0))})
    meshes = {name: quad(*axes) for name, axes in walls.items()}
    shapes = [sp.Shape(n, sp.mesh_path(n), "Floor" if n == "Floor" else "White") for n in walls]
    if window:  # a pane of glass 0.02 thick: two quads facing out of the slab
        meshes["PaneOut"] = quad((-1.01, 0.1, -0.2), (0, 0, 0.4), (0, 0.4, 0))
        meshes["PaneIn"] = quad((-0.99, 0.1, -0.2), (0, 0.4, 0), (0, 0, 0.4))
        shapes += [sp.Shape(n, sp.mesh_path(n), "Glass") for n in ("PaneOut", "PaneIn")]
    cam = camera(res, fov=80.0, to_world=translate(0, 0, 0.95))
    world = sp.World("envmap", texture="textures/sky.exr", to_world=BLENDER_ENVMAP)
    package = sp.ScenePackage(cam, materials, shapes, [], world, max_path_length)
    return package, meshes, {"textures/sky.exr": sky_texture(BLENDER_ENVMAP)}


def empty(res=16):
    return sp.ScenePackage(camera(res)), {}


def black(res=16):
    package, meshes = cornell(res)
    package.lights = []
    return package, meshes


# ---------------------------------------------------------------------------------------------
# Variants and writing
# ---------------------------------------------------------------------------------------------
def scaled(package, s):
    """Every length times ``s`` (camera clip range included); area-light radiance unchanged."""
    m = np.diag([s, s, s, 1.0])

    def world(t):
        return tuple(map(tuple, m @ np.asarray(t, float)))

    package.camera.to_world = world(package.camera.to_world)
    package.camera.near *= s
    package.camera.far *= s
    for shape in package.shapes:
        shape.to_world = world(shape.to_world)
    for light in package.lights:
        light.to_world = world(light.to_world)
        light.position = tuple(s * p for p in light.position)
    return package


def powered(package, p):
    """Every emitter (lights, emissive materials, world) times ``p``."""
    for light in package.lights:
        light.radiance = tuple(p * c for c in light.radiance)
        light.intensity = tuple(p * c for c in light.intensity)
    for mat in package.materials.values():
        mat.radiance = tuple(p * c for c in mat.radiance)
    if package.world is not None:
        package.world.radiance = tuple(p * c for c in package.world.radiance)
        package.world.strength *= p
    return package


def write(folder, builder, scale=1.0, power=1.0, **options):
    """Build a scene, apply ``scale`` / ``power``, write it to ``folder``; return the folder."""
    package, meshes, *textures = builder(**options)
    if scale != 1.0:
        scaled(package, scale)
    if power != 1.0:
        powered(package, power)
    folder = pathlib.Path(folder)
    images = textures[0] if textures else {}
    with tempfile.TemporaryDirectory() as tmp:
        files = {}
        for i, (name, image) in enumerate(images.items()):
            files[name] = pathlib.Path(tmp) / f"{i}{pathlib.Path(name).suffix}"
            write_exr(files[name], {c: image[..., k] for k, c in enumerate("RGB")})
        sp.write_package(folder, package, meshes, textures=files)
    return folder


ALL = {f.__name__: f for f in (cornell, glass_caustic, mirror_wall, enclosed_emitter, rough_metal,
                               two_lights, sky_room, empty, black)}
