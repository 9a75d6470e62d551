"""Gather stage: Blender's evaluated depsgraph -> scene package data classes and numpy mesh arrays.

Geometry comes from ``depsgraph.object_instances`` (modifiers and instancing applied), read with
``foreach_get`` into numpy: one ``MeshData`` per (mesh datablock, material slot), shared by every
instance of it.  Problems are collected over the whole scene and raised once, as one
``ExportError`` listing every object, material, light and setting at fault.
"""

import math

import bpy
import numpy as np

from ..core.scene_package import Camera, Light, MeshData, ScenePackage, Shape, mesh_path
from .materials import Unsupported, gather_material, gather_world

_FOV_AXIS = {"AUTO": "larger", "HORIZONTAL": "x", "VERTICAL": "y"}
_RAY_VISIBILITY = ("visible_camera", "visible_diffuse", "visible_glossy", "visible_transmission",
                   "visible_shadow")
_AREA_SHAPES = {"SQUARE": "rectangle", "RECTANGLE": "rectangle", "DISK": "disk", "ELLIPSE": "disk"}


class ExportError(ValueError):
    """A scene that cannot be exported exactly; the message lists every offending item."""


def gather_scene(scene, depsgraph, max_path_length):
    """``(ScenePackage, meshes {name: MeshData}, textures {package path: source file})``."""
    problems, textures = [], {}
    camera = _guarded(problems, f"camera of scene {scene.name!r}", _gather_camera, scene, depsgraph)
    shapes, lights = _Instances(textures, problems), []
    for instance in depsgraph.object_instances:
        obj = instance.object
        if not _renders(instance):
            continue
        matrix = np.array(instance.matrix_world, dtype=np.float64)
        if obj.type == "LIGHT":
            light = _guarded(problems, f"light {obj.name!r}", gather_light, obj, matrix, shapes.unique_name(obj, instance))
            lights += [(obj, light)] if light is not None else []
        elif obj.type == "MESH":
            shapes.add(obj, instance, matrix)
    world = _guarded(problems, "world", gather_world, scene.world, textures)
    problems += shapes.material_problems()
    problems += [f"light {obj.name!r}: {reason}" for obj, light in lights
                 if (reason := sphere_overlap_problem(light, shapes.distance, camera)
                     or soft_falloff_problem(obj.data, light, shapes.distance)
                     or sun_view_problem(light, camera))]
    lights = [light for _, light in lights]
    if problems:
        raise ExportError(f"cannot export scene {scene.name!r} exactly ({len(problems)} problem(s)):\n  - "
                          + "\n  - ".join(problems))
    package = ScenePackage(camera=camera, materials=shapes.materials, shapes=shapes.shapes, lights=lights,
                           world=world, max_path_length=int(max_path_length),
                           generator=f"Auto-blend / Blender {bpy.app.version_string}",
                           source=bpy.path.basename(bpy.data.filepath))
    return package, shapes.meshes, textures


def _guarded(problems, what, function, *args):
    try:
        return function(*args)
    except Unsupported as reason:
        problems.append(f"{what}: {reason}")
        return None


def _renders(instance):
    """False for objects switched off for rendering (the instancer's switch counts too)."""
    objects = [instance.object] + ([instance.parent] if instance.is_instance and instance.parent else [])
    return not any(o.original.hide_render for o in objects)


# ---- camera -----------------------------------------------------------------------------------

def _gather_camera(scene, depsgraph):
    if scene.camera is None:
        raise Unsupported("the scene has no camera")
    obj = scene.camera.evaluated_get(depsgraph)
    data, render = obj.data, scene.render
    dof = data.dof
    checks = ((data.type != "PANO", "a panoramic camera (only perspective and orthographic)"),
              (data.shift_x == 0 and data.shift_y == 0, "lens shift"),
              (not dof.use_dof or data.type == "PERSP", "depth of field on an orthographic camera"),
              (not dof.use_dof or dof.aperture_blades == 0, f"a {dof.aperture_blades}-bladed aperture (only "
                                                            "round: Blades 0)"),
              (not dof.use_dof or dof.aperture_ratio == 1.0, f"aperture ratio {dof.aperture_ratio:g} (only 1)"),
              (not dof.use_dof or np.allclose(obj.matrix_world.to_scale(), 1.0, rtol=1e-6),
               "depth of field on a scaled camera object (its scale would scale the lens)"),
              (render.pixel_aspect_x == render.pixel_aspect_y, "non-square pixels"))
    unsupported = [what for ok, what in checks if not ok]
    if unsupported:
        raise Unsupported(f"camera {obj.name!r} uses {', '.join(unsupported)}")
    sensor = data.sensor_height if data.sensor_fit == "VERTICAL" else data.sensor_width
    resolution = tuple(int(r * render.resolution_percentage / 100) for r in
                       (render.resolution_x, render.resolution_y))
    to_world = _without_scale(np.array(obj.matrix_world, dtype=np.float64))
    camera = Camera(to_world=to_world, fov_deg=math.degrees(2.0 * math.atan(sensor / (2.0 * data.lens))),
                    resolution=resolution, fov_axis=_FOV_AXIS[data.sensor_fit], near=data.clip_start,
                    far=data.clip_end, crop=render_border(render, resolution))
    if data.type == "ORTHO":
        # Ortho Scale spans the sensor-fit axis (AUTO: the larger one), as fov_deg does.
        camera.type, camera.ortho_scale = "orthographic", float(data.ortho_scale)
    if dof.use_dof:
        # Cycles' thin lens: aperture radius = focal length / (2 f-stop), the lens in mm.
        camera.aperture_radius = data.lens * 1e-3 / (2.0 * max(dof.aperture_fstop, 1e-5))
        camera.focus_distance = _focus_distance(dof, to_world, depsgraph)
    return camera


def render_border(render, resolution):
    """The render border as the package's crop ``(x, y, width, height)`` (pixels of the full frame,
    y from the top), None without one.

    Blender turns the border into pixels by truncating float32 products, ``border.xmin * width``
    (``render_init_from_main``), with ``min_y`` at the bottom of the frame; the pipeline always
    renders the crop (``addon/cycles.py`` turns Crop to Border on), so both renderers' images are
    the crop's pixels.  A border covering the whole frame is no crop.
    """
    if not render.use_border:
        return None
    width, height = resolution
    x0, x1 = (int(np.float32(b) * np.float32(width)) for b in (render.border_min_x, render.border_max_x))
    y0, y1 = (int(np.float32(b) * np.float32(height)) for b in (render.border_min_y, render.border_max_y))
    if x1 - x0 < 1 or y1 - y0 < 1:
        raise Unsupported(f"the render border is {x1 - x0} x {y1 - y0} pixels of the {width}x{height} frame; "
                          "it needs at least one pixel (Blender: 'Image too small')")
    if (x0, y0, x1, y1) == (0, 0, width, height):
        return None
    return (x0, height - y1, x1 - x0, y1 - y0)


def _focus_distance(dof, to_world, depsgraph):
    """Blender's focus distance: the Focus Object's distance along the view axis, else Distance."""
    if dof.focus_object is None:
        return max(float(dof.focus_distance), 1e-5)
    target = np.array(dof.focus_object.evaluated_get(depsgraph).matrix_world, dtype=np.float64)[:3, 3]
    return max(abs(float(np.dot(-to_world[:3, 2], target - to_world[:3, 3]))), 1e-5)


def _without_scale(matrix):
    out = matrix.copy()
    out[:3, :3] /= np.linalg.norm(out[:3, :3], axis=0)
    return out


# ---- lights -----------------------------------------------------------------------------------

def gather_light(obj, matrix, name):
    """A package ``Light`` for a Blender light object at ``matrix``, None when it emits nothing.

    Of the object's ray visibility only ``visible_camera`` may be off (Cycles then skips the light
    on camera rays, the package's ``visible_camera``); a point or spot light of radius 0 is never
    hit by a ray, so for them the switch changes nothing.  A point or spot light of radius > 0 is a
    sphere light (``soft_falloff_problem`` says when its Soft Falloff keeps it from being one).
    """
    light = obj.data
    hidden = [v for v in _RAY_VISIBILITY if v != "visible_camera" and not getattr(obj, v)]
    if hidden:
        raise Unsupported(f"ray visibility {', '.join(hidden)} off is not supported (only camera may be off)")
    _check_light(light)
    color = np.array(light.color, dtype=np.float64) * light.energy * 2.0 ** light.exposure
    if not color.max() > 0.0:
        return None
    if light.type == "AREA":
        entry = _area_light(light, matrix, name, color)
        entry.visible_camera = bool(obj.visible_camera)
        return entry
    if light.type == "SUN":
        return _sun_light(obj, matrix, name, color)
    if light.type not in ("POINT", "SPOT"):
        raise Unsupported(f"light type {light.type} is not supported (area, point, spot and sun are)")
    if light.shadow_soft_size > 0.0:
        return _sphere_light(obj, matrix, name, color)
    intensity = tuple(color / (4.0 * math.pi))  # W/sr of an isotropic point: Power / 4 pi
    if light.type == "POINT":
        return Light("point", name, position=tuple(matrix[:3, 3]), intensity=intensity)
    return Light("spot", name, intensity=intensity, **_spot_cone(light, matrix))


def _sphere_light(obj, matrix, name, color):
    """A point or spot light of radius r > 0: Cycles' sphere light, radiance Power / (4 pi^2 r^2) x Color.

    Cycles normalises a point or spot light by its sphere's area, 4 pi r^2 (``Light::area``; 1 with
    Normalize off), and turns flux into radiance with 1 / pi; Power = pi x area x radiance.  A spot's
    sphere sends each ray the spot's attenuation of that ray's direction (``spot_light_sample``: the
    cone of the spot of radius 0, applied to every point of the sphere).  The object's scale does
    not change the radius.  Cycles' BSDF rays see such a light only with Multiple Importance on.
    """
    light = obj.data
    if not light.cycles.use_multiple_importance_sampling:
        raise Unsupported(f"{light.type.lower()} light {light.name!r} of radius {light.shadow_soft_size:g} has "
                          "Multiple Importance off (Cycles' rays then never hit it, mirrors do not show it); "
                          "turn it on")
    radius = float(light.shadow_soft_size)
    area = 4.0 * math.pi * radius ** 2 if light.normalize else 1.0
    radiance = tuple(color / (math.pi * area))
    if light.type == "POINT":
        return Light("sphere", name, position=tuple(matrix[:3, 3]), radius=radius, radiance=radiance,
                     visible_camera=bool(obj.visible_camera))
    return Light("spot_sphere", name, radius=radius, radiance=radiance, visible_camera=bool(obj.visible_camera),
                 **_spot_cone(light, matrix))


def _sun_light(obj, matrix, name, color):
    """A sun along its local -Z: irradiance Strength x Color (W/m^2) and its Angle.

    Cycles' sun of Angle t is a cone of half-angle t/2 of uniform radiance Strength / (pi sin^2(t/2))
    (``distant.eval_fac`` with Normalize on), whose irradiance on a surface facing it is Strength;
    Normalize off makes the radiance Strength itself.  ``sun_view_problem`` says when a sun hidden
    from the camera cannot be exported.
    """
    light = obj.data
    if light.angle > 0.0 and not light.normalize:
        raise Unsupported(f"sun {light.name!r} has Normalize off; turn it on")
    if light.angle > 0.0 and not light.cycles.use_multiple_importance_sampling:
        raise Unsupported(f"sun {light.name!r} has Multiple Importance off (Cycles' rays then never hit its disk, "
                          "mirrors do not show it); turn it on")
    direction = -matrix[:3, 2] / np.linalg.norm(matrix[:3, 2])
    return Light("sun", name, direction=tuple(direction), irradiance=tuple(color),
                 angle_deg=math.degrees(light.angle), visible_camera=bool(obj.visible_camera))


def sun_view_problem(entry, camera):
    """Why a sun hidden from the camera cannot be exported (None when it can).

    Cycles' camera rays do not see a sun whose Camera ray visibility is off (Blender's default); the
    Mitsuba sky (``trainer/render/mitsuba/sky.py``) is one environment emitter that camera rays see,
    so such a sun of angle > 0 is refused when its disk may come into view: within its half-angle
    of the view's cone (perspective: the frame's half-diagonal around the view axis; orthographic:
    the view axis itself).  A sun of angle 0 is never seen.
    """
    if entry.type != "sun" or entry.visible_camera or entry.angle_deg == 0.0 or camera is None:
        return None
    forward = -np.asarray(camera.to_world, dtype=np.float64)[:3, 2]
    towards = -np.asarray(entry.direction, dtype=np.float64)
    off_axis = math.degrees(math.acos(min(max(float(np.dot(forward, towards)), -1.0), 1.0)))
    if off_axis > _view_half_diagonal_deg(camera) + entry.angle_deg / 2.0:
        return None
    return (f"sun of angle {entry.angle_deg:.3g} deg is hidden from the camera but may be in view "
            f"({off_axis:.3g} deg off the view axis): turn on its Camera ray visibility, or set its Angle to 0")


def _view_half_diagonal_deg(camera):
    if camera.type == "orthographic":
        return 0.0
    width, height = camera.resolution
    axis = camera.fov_axis if camera.fov_axis != "larger" else ("x" if width >= height else "y")
    spanned = width if axis == "x" else height
    half = math.tan(math.radians(camera.fov_deg) / 2.0)
    return math.degrees(math.atan(half * math.hypot(width, height) / spanned))


# A soft-falloff point or spot light is exported as a sphere when no geometry is nearer than this
# many radii: there both subtend a cone of radiance L (half-angle atan(r/d) for Cycles' disk facing
# the shading point, asin(r/d) for the sphere; a spot's attenuation of the ray direction applies to
# both alike), and their irradiance differs by at most (r/d)^2 < 0.1% of the unattenuated one.
SOFT_FALLOFF_DISTANCE = 32.0


def _sphere_centre(entry):
    return np.asarray(entry.position if entry.type == "sphere" else np.asarray(entry.to_world)[:3, 3], np.float64)


def sphere_overlap_problem(entry, distance, camera):
    """Why a sphere light (a point or spot light of radius > 0) reaching into geometry or holding the
    camera cannot be exported (None when it can).

    Cycles' sphere light is not a surface: it lights and shows what lies inside it, while the
    package's sphere is an emitting surface, dark from inside.  ``distance(point, within)`` is the
    distance from a point to the nearest triangle of the scene (inf beyond ``within``).
    """
    if entry.type not in ("sphere", "spot_sphere"):
        return None
    centre = _sphere_centre(entry)
    nearest = distance(centre, entry.radius)
    if nearest < entry.radius:
        return (f"its sphere (radius {entry.radius:.3g}) reaches into geometry {nearest:.3g} from its centre: "
                "Cycles lights what lies inside a sphere light, the export would not; move the light or make "
                "its radius smaller")
    if camera is not None and np.linalg.norm(np.asarray(camera.to_world)[:3, 3] - centre) < entry.radius:
        return f"the camera is inside its sphere (radius {entry.radius:.3g}); move the light or make its radius smaller"
    return None


def soft_falloff_problem(light, entry, distance):
    """Why a soft-falloff point or spot light cannot be exported as a sphere light (None when it can).

    ``distance(point, within)`` is the distance from a point to the scene's nearest triangle (inf beyond ``within``).
    """
    if entry.type not in ("sphere", "spot_sphere") or not light.use_soft_falloff:
        return None
    nearest = distance(_sphere_centre(entry), SOFT_FALLOFF_DISTANCE * entry.radius)
    if nearest >= SOFT_FALLOFF_DISTANCE * entry.radius:
        return None
    return (f"Soft Falloff is on and geometry lies {nearest:.3g} from it, nearer than {SOFT_FALLOFF_DISTANCE:g} "
            f"radii ({SOFT_FALLOFF_DISTANCE * entry.radius:.3g}): Cycles' soft falloff (a disk facing each "
            "shading point) differs from a sphere light there; turn Soft Falloff off (a sphere light, exact) "
            "or make the radius smaller")


def _box_distance(point, box):
    lo, hi = box
    return float(np.linalg.norm(np.maximum(np.maximum(lo - point, point - hi), 0.0)))


def triangle_distance(point, a, b, c):
    """Distance from ``point`` to the nearest of the triangles ``(a, b, c)`` ((M, 3) corner arrays):
    to the plane where the point projects inside a triangle, else to the nearest edge."""
    normal = np.cross(b - a, c - a)
    length = np.linalg.norm(normal, axis=1)
    unit = normal / np.where(length > 0.0, length, 1.0)[:, None]
    height = np.einsum("ij,ij->i", point - a, unit)
    foot = point - height[:, None] * unit
    inside = length > 0.0
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(v - u, foot - u), normal) >= 0.0
    nearest = np.where(inside, np.abs(height), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        edge = v - u
        squared = np.einsum("ij,ij->i", edge, edge)
        t = np.clip(np.einsum("ij,ij->i", point - u, edge) / np.where(squared > 0.0, squared, 1.0), 0.0, 1.0)
        nearest = np.minimum(nearest, np.linalg.norm(point - u - t[:, None] * edge, axis=1))
    return float(nearest.min(initial=np.inf))


def _check_light(light):
    factors = [f for f in ("diffuse_factor", "specular_factor", "transmission_factor") if getattr(light, f) != 1.0]
    if factors:
        raise Unsupported(f"light {light.name!r} has {', '.join(factors)} != 1")
    if light.use_temperature:
        raise Unsupported(f"light {light.name!r} uses a blackbody temperature; set its colour instead")
    if light.use_nodes:
        raise Unsupported(f"light {light.name!r} uses shader nodes")
    if not light.use_shadow:
        raise Unsupported(f"light {light.name!r} casts no shadows; turn Shadow on")


def _area_light(light, matrix, name, color):
    """Rectangle (square) or disk; an ellipse is the package's disk of diameter ``size`` with its
    local Y scaled by ``size_y / size`` (the uniform density of a disk stays uniform under the map)."""
    if not math.isclose(light.spread, math.pi, rel_tol=1e-6):
        raise Unsupported(f"area light {light.name!r} has spread {math.degrees(light.spread):g} deg; 180 is required")
    if not light.normalize:
        raise Unsupported(f"area light {light.name!r} has Normalize off; turn it on")
    shape = _AREA_SHAPES[light.shape]
    size_y = light.size_y if light.shape in ("RECTANGLE", "ELLIPSE") else light.size
    if shape == "disk" and light.size > 0.0:
        matrix = matrix @ np.diag([1.0, size_y / light.size, 1.0, 1.0])
    entry = Light("area", name, to_world=tuple(map(tuple, matrix)), shape=shape,
                  size=(light.size, size_y) if shape == "rectangle" else (light.size,))
    area = entry.area()
    if not area > 0.0:
        raise Unsupported(f"area light {light.name!r} has zero area")
    entry.radiance = tuple(color / (math.pi * area))  # Lambertian emitter: Power = pi * Area * Radiance
    return entry


def _spot_cone(light, matrix):
    """A spot's frame and cone: cutoff = half the Spot Size; Spot Blend b ends Cycles' smoothstep at
    ``cos w = cos c + (1 - cos c) b``, the package's ``beam_width_deg`` w (trainer/render/mitsuba/spot.py)."""
    scale = np.linalg.norm(matrix[:3, :3], axis=0)
    if not np.allclose(scale, scale[0], rtol=1e-6):
        raise Unsupported(f"spot light {light.name!r} is scaled non-uniformly (an elliptic cone)")
    half = light.spot_size / 2.0
    cos_beam = math.cos(half) + (1.0 - math.cos(half)) * min(max(light.spot_blend, 0.0), 1.0)
    cutoff = math.degrees(half)
    return {"to_world": tuple(map(tuple, _without_scale(matrix))), "cutoff_deg": cutoff,
            "beam_width_deg": min(math.degrees(math.acos(min(cos_beam, 1.0))), cutoff)}


# ---- meshes -----------------------------------------------------------------------------------

class _Instances:
    """Shapes, their materials and the shared mesh arrays, accumulated over the instances."""

    def __init__(self, textures, problems):
        self.textures, self.problems = textures, problems
        self.shapes, self.materials, self.meshes = [], {}, {}
        self._parts = {}             # mesh pointer -> [(material slot, mesh name)]
        self._mesh_names = set()
        self._names = set()
        self._material_errors = {}   # material name -> (reason, [object names])
        self._shape_meshes = []      # mesh name of each shape
        self._uv_names = {}          # mesh name -> name of its render UV map (None: no UVs)

    def unique_name(self, obj, instance):
        base = f"{instance.parent.name}/{obj.name}" if instance.is_instance and instance.parent else obj.name
        name, count = base, 1
        while name in self._names:
            count += 1
            name = f"{base}.{count}"
        self._names.add(name)
        return name

    def add(self, obj, instance, matrix):
        hidden = [v for v in _RAY_VISIBILITY if not getattr(obj, v)]
        if hidden:
            self.problems.append(f"object {obj.name!r}: ray visibility {', '.join(hidden)} off is not supported")
            return
        try:
            parts = self._mesh_parts(obj.data, _wants_tangents(obj))
        except Unsupported as reason:
            self.problems.append(f"object {obj.name!r}: {reason}")
            return
        if not parts:
            return
        name = self.unique_name(obj, instance)
        for slot, mesh_name in parts:
            material = obj.material_slots[slot].material if slot < len(obj.material_slots) else None
            key = self._material(material, obj.name, mesh_name)
            if key is not None and self.materials[key].normal_mapped():
                key = self._normal_mapped(key, material, obj, mesh_name, matrix)
            if key is not None:
                suffix = f".{slot}" if len(parts) > 1 else ""
                self.shapes.append(Shape(name + suffix, mesh_path(mesh_name), key, tuple(map(tuple, matrix))))
                self._shape_meshes.append(mesh_name)

    def _material(self, material, object_name, mesh_name):
        key = material.name if material is not None else "<none>"
        if key in self.materials:
            return self._textured_needs_uvs(key, object_name, mesh_name)
        if key in self._material_errors:
            self._material_errors[key][1].append(object_name)
            return None
        try:
            self.materials[key] = gather_material(material, self.textures)
        except Unsupported as reason:
            self._material_errors[key] = (str(reason), [object_name])
            return None
        return self._textured_needs_uvs(key, object_name, mesh_name)

    def _textured_needs_uvs(self, key, object_name, mesh_name):
        if self.materials[key].textured() and self.meshes[mesh_name].uvs is None:
            self.problems.append(f"object {object_name!r}: material {key!r} is textured but the mesh has no UV map")
            return None
        return key

    def _normal_mapped(self, key, material, obj, mesh_name, matrix):
        """The material key, or None (a problem noted) where a normal map cannot be reproduced on
        this object: its UV map is not the mesh's render UV map, or the object's transform is not a
        rotation and uniform positive scale (Cycles builds the perturbed normal in object space
        with unnormalised interpolated vectors, the Mitsuba side in world space: equal only then)."""
        uv_name = self._uv_names.get(mesh_name)
        wanted = {name for name in _normal_map_uv_names([material]) if name}
        wrong = sorted(wanted - {uv_name})
        linear = np.asarray(matrix, np.float64)[:3, :3]
        scale = np.linalg.norm(linear, axis=0)
        similar = np.allclose(linear.T @ linear, np.diag(scale ** 2), rtol=1e-5, atol=1e-9 * scale.max() ** 2) \
            and np.allclose(scale, scale[0], rtol=1e-5) and np.linalg.det(linear) > 0.0
        if wrong:
            self.problems.append(f"object {obj.name!r}: material {key!r} has a normal map on UV map(s) "
                                 f"{', '.join(wrong)}, not the mesh's render UV map {uv_name!r} (only that one is exported)")
            return None
        if not similar:
            self.problems.append(f"object {obj.name!r}: material {key!r} has a normal map and the object is scaled "
                                 "non-uniformly, sheared or mirrored (not supported: apply the scale)")
            return None
        return key

    def distance(self, point, within):
        """Distance from ``point`` to the nearest triangle of the shapes; inf when none is within
        ``within`` (a shape whose bounding box is farther is not looked at)."""
        nearest = math.inf
        for shape, mesh_name in zip(self.shapes, self._shape_meshes):
            mesh = self.meshes[mesh_name]
            if not len(mesh.faces):
                continue
            matrix = np.asarray(shape.to_world, dtype=np.float64)
            positions = np.asarray(mesh.positions, np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
            if _box_distance(point, (positions.min(axis=0), positions.max(axis=0))) <= min(within, nearest):
                nearest = min(nearest, triangle_distance(point, *positions[mesh.faces].transpose(1, 0, 2)))
        return nearest if nearest <= within else math.inf

    def material_problems(self):
        return [f"material {name!r} (objects {', '.join(sorted(set(users)))}): {reason}"
                for name, (reason, users) in self._material_errors.items()]

    def _mesh_parts(self, mesh, tangents=False):
        key = (mesh.as_pointer(), tangents)
        if key not in self._parts:
            split = split_by_material(*mesh_arrays(mesh, tangents))
            uv_layer = _render_uv_layer(mesh)
            parts = []
            for slot, data in split:
                name = self._mesh_name(f"{mesh.name}.{slot}" if len(split) > 1 else mesh.name)
                self.meshes[name] = data
                self._uv_names[name] = None if uv_layer is None else uv_layer.name
                parts.append((slot, name))
            self._parts[key] = parts
        return self._parts[key]

    def _mesh_name(self, base):
        name, count = base, 1
        while mesh_path(name) in self._mesh_names:
            count += 1
            name = f"{base}_{count}"
        self._mesh_names.add(mesh_path(name))
        return name


def _array(collection, attribute, count, dtype, width=1):
    out = np.empty(count * width, dtype=dtype)
    collection.foreach_get(attribute, out)
    return out.reshape(-1, width) if width > 1 else out


def _render_uv_layer(mesh):
    return next((layer for layer in mesh.uv_layers if layer.active_render), None)


def _normal_map_uv_names(materials):
    """UV map names of the Normal Map nodes in the materials ("" for the render UV map)."""
    return [node.uv_map for material in materials if material is not None and material.node_tree is not None
            for node in material.node_tree.nodes if node.bl_idname == "ShaderNodeNormalMap"]


def _wants_tangents(obj):
    """Whether a material of the object has a Normal Map node (its mesh then carries tangents)."""
    return bool(_normal_map_uv_names([slot.material for slot in obj.material_slots]))


def mesh_arrays(mesh, tangents=False):
    """``(MeshData, material index per triangle)`` of an evaluated mesh, all with ``foreach_get``.

    Flat meshes keep Blender's vertices.  Smooth-shaded or UV-mapped ones get one vertex per face
    corner, carrying Blender's corner normals (sharp edges and flat faces included) and UVs; with
    ``tangents`` (and a UV map) also the MikkTSpace tangent and bitangent sign of the render UV map
    per corner (``calc_tangents``: what Cycles interpolates for a tangent-space Normal Map node).
    """
    triangles = mesh.loop_triangles
    count = len(triangles)
    corners = _array(triangles, "loops", count, np.int32, 3)
    material = _array(triangles, "material_index", count, np.int32)
    smooth = bool(_array(triangles, "use_smooth", count, bool).any()) if count else False
    positions = _array(mesh.vertices, "co", len(mesh.vertices), np.float32, 3)
    corner_vertex = _array(mesh.loops, "vertex_index", len(mesh.loops), np.int32)
    uv_layer = _render_uv_layer(mesh)
    if not smooth and uv_layer is None:
        return MeshData(positions, corner_vertex[corners]), material
    normals = _array(mesh.corner_normals, "vector", len(mesh.loops), np.float32, 3) if smooth else None
    uvs = _array(uv_layer.data, "uv", len(mesh.loops), np.float32, 2) if uv_layer is not None else None
    frames = _tangents(mesh, uv_layer) if tangents and uv_layer is not None and count else None
    return MeshData(positions[corner_vertex], corners, normals, uvs, frames), material


def _tangents(mesh, uv_layer):
    """(corners, 4): Blender's MikkTSpace tangent (xyz) and bitangent sign (w) per face corner."""
    try:
        mesh.calc_tangents(uvmap=uv_layer.name)
    except RuntimeError as error:   # n-gons of more than four corners
        raise Unsupported(f"mesh {mesh.name!r}: tangents for its normal map cannot be computed ({error}); "
                          "triangulate its n-gons") from None
    frames = np.empty((len(mesh.loops), 4), np.float32)
    frames[:, :3] = _array(mesh.loops, "tangent", len(mesh.loops), np.float32, 3)
    frames[:, 3] = _array(mesh.loops, "bitangent_sign", len(mesh.loops), np.float32)
    return frames


def split_by_material(data, material):
    """``[(slot, MeshData)]``: one entry per material slot the triangles use (none for no triangles)."""
    slots = np.unique(material)
    if len(slots) <= 1:
        return [(int(slot), data) for slot in slots]
    return [(int(slot), _subset(data, material == slot)) for slot in slots]


def _subset(data, triangles):
    """The triangles selected by a mask, with only the vertices they use."""
    used, faces = np.unique(data.faces[triangles], return_inverse=True)
    rows = [None if a is None else a[used] for a in (data.normals, data.uvs, data.tangents)]
    return MeshData(data.positions[used], faces.reshape(-1, 3), *rows)
