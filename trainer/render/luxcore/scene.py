"""Scene package -> LuxCore scene description (plain data; ``pyluxcore`` is never imported here).

``convert(package_dir)`` returns a ``LuxScene``: the ``scene.*`` properties LuxCore parses and the
world-space triangle meshes to define, built with the same mesh reading, degenerate-triangle rule
and two-sided-emitter copy as the Mitsuba loader (``trainer.render.mitsuba.scene``), so both renderers see
the same triangles, and with its unit size (geometry centred, diagonal 1; point intensities
times ``scale**2``), so both renderers get the same relative ray-offset precision.  The LuxCore process itself runs in a child process (``trainer.render.luxcore.render``).

Conversions, each checked against Mitsuba's tagged path tracer (``docs/luxcore.md``):

- camera: ``lookat`` from Blender's -Z / +Y; ``fieldofview`` spans the *smaller* image axis, so
  ``fov_axis`` x / y / larger is converted exactly with ``tan``; ``screenwindow`` is the default
  one moved down by one pixel, which undoes LuxCore's one-row offset (its perspective camera maps
  film row ``y`` to raster ``H - y - 1`` instead of ``H - y``);
- ``diffuse`` -> ``matte``; smooth ``conductor`` -> ``mirror`` (``kr`` = color: Fresnel 1, as
  Mitsuba's ``conductor`` with ``material='none'``); smooth ``dielectric`` -> ``glass``
  (``kr`` = the reflection colour, ``kt`` = color, exterior IOR 1);
- emissive meshes and area lights -> ``emission`` (gain 1, radiance as given), one-sided along the
  triangle normal; two-sided emissive meshes get the flipped copy of the Mitsuba loader.  A light
  object (which must not block camera or BSDF rays) is an IOR-1 ``glass`` with ``kr`` 0: rays go
  straight through it, shadow rays stop at it (as in the package spec), but LuxCore counts the
  crossing as a specular bounce towards the path depth (the Mitsuba tracer does not);
- an area light hidden from the camera (``visible_camera`` off) -> its object's ``camerainvisible``:
  LuxCore's intersection passes camera rays (the first segment) through it and its BIDIR engines
  do not connect its vertices to the camera; reflected and BSDF rays see it, as in Cycles;
- disk lights -> a ``DISK_SEGMENTS``-gon of the same area (the only geometric approximation);
- constant world -> ``constantinfinite`` (color = radiance, gain 1);
- envmap world -> ``infinite`` with the package's image file, ``gain`` = strength, ``gamma`` 1
  (LuxCore's default 2.2 decodes even an EXR: 1.42x brighter measured), and the
  ``transformation`` of ``envmap_transformation`` (Blender's lookup mirrored in x, then the
  package's rotation), under which LuxCore's bilinear lookup at (u W - 0.5, v H - 0.5), wrapping,
  reads the texels Cycles reads.

Refused with a ``ScenePackageError`` naming the entry (LuxCore has no matching model, or its
match was not verified): dielectrics where LuxCore's radiance scaling would show (its glass
divides radiance by IOR^2 on the way in and multiplies on the way out, Mitsuba's Radiance mode;
Cycles, and so the project's Mitsuba tracers, do neither: an emitter inside IOR-1.5 glass came out
0.48x, a floor seen through an open water sheet 0.79x in LuxCore BDPT); the factors cancel on
every path that enters and leaves, so open dielectric surfaces and emitters or the camera inside
glass are refused (``_check_dielectrics``); image textures, rough conductors and rough dielectrics (LuxCore's
``metal2`` / ``roughglass`` use other Fresnel and microfacet terms), point lights (LuxCore's
bidirectional engines are biased with them), spot lights (another falloff curve; of radius > 0 a sphere with a cone, which LuxCore has not), sun lights (in or out of an envmap sky: LuxCore's ``distant`` light is an ``InfiniteLightSource`` that is not an environment light, so no ray ever hits its cone; Cycles' is hit by BSDF rays), orthographic cameras and the render border (crop; none verified), and shapes without a usable triangle.
"""

import dataclasses
import math
import pathlib

import numpy as np

from addon.core import scene_package as sp
from trainer.render.geometry import EMITTER_OFFSET, Mesh, UnitSize, flipped_behind, world_mesh

DISK_SEGMENTS = 256
# The LuxCore material of a light object: a pass-through interface (IOR 1 on both sides, no
# reflection) that carries the emission.
LIGHT_OBJECT = {"type": "glass", "kr": [0.0, 0.0, 0.0], "kt": [1.0, 1.0, 1.0],
                "interiorior": 1.0, "exteriorior": 1.0}
# Equirectangular lookups.  Blender: world direction (x, y, z) -> u = 0.5 - atan2(y, x) / 2pi,
# v = acos(z) / pi from the top; the package's envmap ``to_world`` maps Mitsuba's envmap frame to
# the world, and Mitsuba's frame is Blender's lookup frame through ``BLENDER_FROM_MITSUBA``
# (``addon/export/materials.py`` ENVMAP_TO_WORLD, with the Mapping node's rotation in ``to_world``).
# LuxCore (``EnvLightSource::ToLatLongMapping``): light-local (x, y, z) -> u = atan2(y, x) / 2pi,
# v = acos(z) / pi from the top; local = ``LUXCORE_FROM_BLENDER`` x Blender's lookup direction
# gives the same (u, v).
BLENDER_FROM_MITSUBA = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
LUXCORE_FROM_BLENDER = np.diag([-1.0, 1.0, 1.0])


@dataclasses.dataclass
class LuxScene:
    props: dict              # LuxCore property name -> value (str, float or list of floats)
    meshes: dict             # mesh name -> (positions float32 (N, 3), faces int32 (M, 3)), world space
    resolution: tuple        # (W, H)
    max_path_length: int     # segments (Mitsuba max_depth)
    package_dir: pathlib.Path
    dropped_triangles: dict  # shape name -> degenerate triangles dropped


def convert(package_dir):
    """Load and validate a package and describe it for LuxCore; unsupported features raise."""
    package_dir = pathlib.Path(package_dir)
    package = sp.load_package(package_dir)
    meshes, dropped, loaded = {}, {}, []
    for shape in package.shapes:
        material = package.materials[shape.material]
        _check_material(shape.material, material, shape.name)
        mesh, dropped[shape.name] = world_mesh(package.root / shape.mesh, shape)
        if len(mesh.faces):
            loaded.append((shape, mesh, material))
    _check_dielectrics(package, loaded)
    unit = UnitSize.of([mesh.positions for _, mesh, _ in loaded])
    props = _camera(package.camera, unit)
    for i, (shape, mesh, material) in enumerate(loaded):
        parts = [dataclasses.replace(mesh, positions=unit.points(mesh.positions))]
        if material.type == "emission" and material.two_sided:
            parts.append(flipped_behind(parts[0], EMITTER_OFFSET))  # at unit size
        for j, part in enumerate(parts):
            _add_object(props, meshes, f"s{i}_{j}", part, f"shape{i}", _material(material))
    for i, light in enumerate(package.lights):
        _add_light(props, meshes, f"l{i}", light, unit)
    if package.world is not None:
        props.update(_world(package.world, package.root))
    return LuxScene(props, meshes, tuple(package.camera.resolution), package.max_path_length,
                    package_dir, dropped)


def _fail(what, message):
    raise sp.ScenePackageError(f"{what}: {message} (not supported by the LuxCore backend)")


# ---------------------------------------------------------------------------------------------
# Camera
# ---------------------------------------------------------------------------------------------
def luxcore_fov(cam):
    """LuxCore's ``fieldofview`` (degrees, across the smaller image axis) of a package camera."""
    width, height = cam.resolution
    axis = cam.fov_axis
    if axis == "larger":
        axis = "x" if width >= height else "y"
    spanned, smaller = (width if axis == "x" else height), min(width, height)
    half = math.tan(math.radians(cam.fov_deg) / 2.0) * smaller / spanned
    return math.degrees(2.0 * math.atan(half))


def screen_window(resolution):
    """LuxCore's default screen window moved down by one pixel (see the module docstring)."""
    width, height = resolution
    aspect = width / height
    x, y = (aspect, 1.0) if aspect >= 1.0 else (1.0, 1.0 / aspect)
    dy = 2.0 * y / height
    return [-x, x, -y - dy, y - dy]


def _camera(cam, unit):
    if cam.aperture_radius > 0.0:
        _fail("camera", "depth of field (its match in LuxCore is not verified)")
    if cam.type != "perspective":
        _fail("camera", f"{cam.type} camera (its match in LuxCore is not verified)")
    if cam.crop is not None:
        _fail("camera", "render border (crop; its match in LuxCore, one row off already, is not verified)")
    m = unit.matrix(cam.to_world)
    origin, forward, up = m[:3, 3], -m[:3, 2], m[:3, 1]
    return {
        "scene.camera.type": "perspective",
        "scene.camera.lookat.orig": _floats(origin),
        "scene.camera.lookat.target": _floats(origin + forward),
        "scene.camera.up": _floats(up),
        "scene.camera.fieldofview": luxcore_fov(cam),
        "scene.camera.screenwindow": screen_window(cam.resolution),
        "scene.camera.cliphither": float(cam.near * unit.scale),
        "scene.camera.clipyon": float(cam.far * unit.scale),
    }


# ---------------------------------------------------------------------------------------------
# Materials and objects
# ---------------------------------------------------------------------------------------------
def _check_material(name, material, shape_name):
    what = f"material {name!r} (used by shape {shape_name!r})"
    if material.opacity is not None:
        alpha = (f"linked to image {material.opacity.path!r}'s alpha" if isinstance(material.opacity, sp.Texture)
                 else f"{material.opacity:g}")
        _fail(what, f"Principled BSDF Alpha {alpha} (opacity; LuxCore's transparency was not "
                    "verified against Cycles' transparent closure)")
    if material.normal_mapped():
        _fail(what, "a normal map (no LuxCore counterpart of Cycles' tangent-space normal map was verified)")
    if material.type == "principled":
        extras = [label for label, on in (("a coat", material.coat_weight > 0.0), ("emission", material.emits())) if on]
        with_extras = f" with {' and '.join(extras)}" if extras else ""
        _fail(what, f"Principled BSDF{with_extras} (Cycles' layering of coat, metal, specular and diffuse "
                    "has no verified LuxCore material)")
    if material.type == "mix":
        _fail(what, "Mix Shader (LuxCore's mix material was not verified against Cycles')")
    if material.type == "add":
        _fail(what, "Add Shader (LuxCore has no additive material verified against Cycles')")
    if material.type != "emission" and isinstance(material.color, sp.Texture):
        _fail(what, f"image texture {material.color.path!r}")
    if material.type in ("conductor", "dielectric") and isinstance(material.roughness, sp.Texture):
        _fail(what, f"{material.type} with a textured roughness")
    elif material.type in ("conductor", "dielectric") and material.alpha() > 0.0:
        _fail(what, f"rough {material.type} (roughness {material.roughness:g})")


def _check_dielectrics(package, loaded):
    """Refuse what LuxCore's dielectric radiance scaling would make differ from Cycles.

    ``loaded``: (shape, world-space mesh, material).  Every dielectric mesh must be closed (every
    edge shared by exactly two triangles once equal positions are merged), and the camera and a
    point of every emitter must be outside glass: their signed winding numbers over the dielectric
    meshes sum to 0 (an outward shell counts +1 inside, an inward one -1, so the cavity of a
    hollow globe is outside).
    """
    glass = [(shape, mesh) for shape, mesh, material in loaded if material.type == "dielectric"]
    if not glass:
        return
    reason = ("LuxCore's glass scales radiance by 1/IOR^2 per crossing and Cycles does not; the "
              "factors cancel only for paths that enter and leave closed dielectrics")
    for shape, mesh in glass:
        if not _is_closed(mesh):
            _fail(f"dielectric shape {shape.name!r}", f"an open surface ({reason})")
    points = {"the camera": np.asarray(package.camera.to_world, dtype=np.float64)[:3, 3]}
    points.update({f"light {light.name!r}": np.asarray(light.to_world, dtype=np.float64)[:3, 3]
                   for light in package.lights if light.type == "area"})
    points.update({f"emissive shape {shape.name!r}": mesh.positions[mesh.faces[0, 0]]
                   for shape, mesh, material in loaded if material.type == "emission"})
    for name, point in points.items():
        windings = {shape.name: _winding(mesh, point) for shape, mesh in glass}
        if sum(windings.values()) != 0:
            inside = ", ".join(repr(n) for n, w in windings.items() if w)
            _fail(name, f"inside dielectric shape(s) {inside} ({reason})")


def _is_closed(mesh):
    """Every edge (vertices merged by position) belongs to exactly two triangles."""
    _, vertex = np.unique(mesh.positions, axis=0, return_inverse=True)
    tri = vertex.reshape(-1)[mesh.faces]
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


def _winding(mesh, point):
    """Signed winding number of a closed mesh around ``point``: the crossings of one ray, each +1
    where the ray leaves through a face's front (outward normal) and -1 through its back."""
    direction = np.array([0.5773, 0.5774, 0.5775])  # off every axis and diagonal
    tri = mesh.positions[mesh.faces]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pvec = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, pvec)   # = -direction . (e1 x e2)
    ok = np.abs(det) > 1e-300
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = point - tri[:, 0]
    u = np.einsum("ij,ij->i", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = (qvec @ direction) * inv
    t = np.einsum("ij,ij->i", e2, qvec) * inv
    hits = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return int(-np.sign(det[hits]).sum())


def _material(material):
    if material.type == "diffuse":
        return {"type": "matte", "kd": _floats(material.color)}
    if material.type == "conductor":
        return {"type": "mirror", "kr": _floats(material.color)}
    if material.type == "dielectric":
        reflection = material.color if material.reflection_color is None else material.reflection_color
        return {"type": "glass", "kr": _floats(reflection), "kt": _floats(material.color),
                "interiorior": float(material.ior), "exteriorior": 1.0}
    return _emitter({"type": "matte", "kd": [0.0, 0.0, 0.0]}, material.radiance)


def _emitter(base, radiance):
    return {**base, "emission": _floats(radiance), "emission.gain": [1.0, 1.0, 1.0],
            "emission.power": 0.0, "emission.efficency": 0.0}


def _add_object(props, meshes, name, mesh, material_name, material):
    meshes[name] = (np.asarray(mesh.positions, dtype=np.float32),
                    np.asarray(mesh.faces, dtype=np.int32))
    for key, value in material.items():
        props[f"scene.materials.{material_name}.{key}"] = value
    props[f"scene.objects.{name}.shape"] = name
    props[f"scene.objects.{name}.material"] = material_name


# ---------------------------------------------------------------------------------------------
# Lights and world
# ---------------------------------------------------------------------------------------------
def _add_light(props, meshes, name, light, unit):
    what = f"light {light.name!r}"
    if light.type == "point":
        _fail(what, "point light: LuxCore's BIDIR engines came out 7-10% brighter than Mitsuba "
                    "with one (docs/luxcore.md)")
    if light.type == "spot_sphere":
        _fail(what, "spot light of radius > 0 (Cycles' sphere with the spot's cone; LuxCore has no such light)")
    if light.type == "sun":
        _fail(what, "sun light (LuxCore's distant light is not intersectable: camera and BSDF rays never "
                    "meet its cone, so a mirror would not show it where Cycles' does; its sun is a sky model; "
                    "angle 0 as sharpdistant was not verified)")
    if light.type != "area":
        _fail(what, f"{light.type} light")
    _add_object(props, meshes, name, _light_mesh(light, unit), f"{name}_m",
                _emitter(LIGHT_OBJECT, light.radiance))
    if not light.visible_camera:
        # Camera rays (the first segment only) go through it; BSDF, shadow and light rays do not.
        props[f"scene.objects.{name}.camerainvisible"] = True


def _light_mesh(light, unit):
    """World-space triangles of an area light, wound so that their normal is the local -Z."""
    if light.shape == "rectangle":
        sx, sy = (float(s) / 2.0 for s in light.size)
        local = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]])
        faces = np.array([[0, 2, 1], [0, 3, 2]])
    else:
        n = DISK_SEGMENTS
        # Radius of the n-gon with the disk's area: same power as the exact disk.
        r = float(light.size[0]) / 2.0 * math.sqrt(2.0 * math.pi / (n * math.sin(2.0 * math.pi / n)))
        phi = 2.0 * math.pi * np.arange(n) / n
        local = np.concatenate([[[0.0, 0.0]], np.stack([r * np.cos(phi), r * np.sin(phi)], 1)])
        faces = np.stack([np.zeros(n, int), (np.arange(n) + 1) % n + 1, np.arange(n) + 1], 1)
    m = unit.matrix(light.to_world)
    positions = np.column_stack([local, np.zeros(len(local))]) @ m[:3, :3].T + m[:3, 3]
    return Mesh(positions, faces, None, None)


def _world(world, root):
    if world.type == "constant":
        return {"scene.lights.world.type": "constantinfinite",
                "scene.lights.world.color": _floats(world.radiance),
                "scene.lights.world.gain": [1.0, 1.0, 1.0]}
    if world.type != "envmap":
        _fail("world", f"{world.type} world")
    return {"scene.lights.world.type": "infinite",
            "scene.lights.world.file": str((root / world.texture).resolve()),
            "scene.lights.world.gamma": 1.0,
            "scene.lights.world.gain": [float(world.strength)] * 3,
            "scene.lights.world.transformation": envmap_transformation(world.to_world)}


def envmap_transformation(to_world):
    """LuxCore's ``transformation`` (column-major) of an ``infinite`` light that looks a package
    envmap's texels up in the directions Blender (and the Mitsuba loader) puts them.

    LuxCore looks up ``inverse(transformation) x direction``; that must be ``LUXCORE_FROM_BLENDER x
    blender_lookup = LUXCORE_FROM_BLENDER x BLENDER_FROM_MITSUBA x inverse(to_world) x direction``.
    """
    to_world = np.asarray(to_world, dtype=np.float64)[:3, :3]
    rotation = to_world @ np.linalg.inv(LUXCORE_FROM_BLENDER @ BLENDER_FROM_MITSUBA)
    m = np.eye(4)
    m[:3, :3] = rotation
    return _floats(m.T.reshape(-1))


def _floats(values):
    return [float(v) for v in values]
