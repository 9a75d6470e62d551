"""Scene package -> Mitsuba 3 scene, with the Cycles -> Mitsuba conversions of NOTES.md.

Meshes are read, degenerate triangles dropped, and placed in world space by ``trainer/render/geometry.py`` (so
the scene's bounding box and the emitter offsets are world-space facts).  Conversions:
opaque BSDFs inside ``twosided`` (the Principled BSDF, ``principled.py``, is two-sided itself); the Mix Shader
as ``blendbsdf``, the Add Shader as ``autoblend_add`` (``add.py``: the sum of its two BSDFs); image textures as
``autoblend_image`` (``image_texture.py``: sRGB decoded after the lookup and other primaries' matrix
applied, as Cycles); a normal map as ``autoblend_normalmap`` around the BSDF (``normalmap.py``, with the
mesh's tangents as vertex attributes); rough Glossy and
Glass as Cycles' GGX closures (``microfacet.py``, alpha = roughness**2) and smooth below ``SMOOTH_ALPHA``; light objects (rectangles, disks, spheres; a spot's sphere with ``autoblend_spot_sphere``, ``spot.py``) are one-sided emitters with a ``null`` BSDF (they do not block
camera or BSDF rays; see the tracer for shadow rays); an emissive mesh (an ``emission``, or a
``principled`` with a ``radiance``) emits from both sides as two copies, the second flipped and
moved behind the first by a tiny world-space offset, because a Mitsuba ``area`` emitter emits from
its front side only; a sun of angle 0 is a ``directional``
emitter, suns of angle > 0 and the world one ``autoblend_sky`` (``sky.py``: Mitsuba takes one
environment emitter); an orthographic camera is ``autoblend_ortho`` (``ortho.py``), the render
border the film's crop window (``LoadedScene.resolution`` is the crop's size).

Unit size: the Mitsuba scene is the package's scene moved and scaled so that its geometry's
bounding box is centred on the origin with a diagonal of 1 (``p_mi = (p - center) * scale``).
Mitsuba offsets spawned rays by ~1e-4 x (1 + |p|), an absolute amount below unit coordinates, so a
mm-sized scene leaked light around every corner (its ``path`` lost half a 1e-3 Cornell box); at
unit size every scene gets the same relative precision.  The image does not change: radiance
(area lights, emissive meshes, the world) is scale-free, and point / spot intensities (W/sr, whose
irradiance falls as I / d^2) are multiplied by ``scale**2``.  Camera positions and clip distances
are scaled too; directions (camera axes, envmap rotation) are unchanged.
"""

import dataclasses
import itertools
import pathlib

import drjit as dr
import mitsuba as mi
import numpy as np

from addon.core import scene_package as sp
from trainer.render.geometry import EMITTER_OFFSET, UnitSize, flipped_behind, world_mesh
from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)
from trainer.render.mitsuba import add as _add  # noqa: F401  (registers autoblend_add)
from trainer.render.mitsuba import image_texture as _image  # noqa: F401  (registers autoblend_image)
from trainer.render.mitsuba import microfacet as _microfacet  # noqa: F401  (registers autoblend_microfacet)
from trainer.render.mitsuba import normalmap
from trainer.render.mitsuba import ortho as _ortho  # noqa: F401  (registers autoblend_ortho)
from trainer.render.mitsuba import principled as _principled  # noqa: F401  (registers autoblend_principled)
from trainer.render.mitsuba.sky import SkyEmitter  # registers autoblend_sky
from trainer.render.mitsuba import spot as _spot  # noqa: F401  (registers autoblend_spot)
from trainer.render.mitsuba import thinlens as _thinlens  # noqa: F401  (registers autoblend_thinlens)

# Local -Z (Blender's emitting direction) onto Mitsuba's local +Z.
FLIP_Z = np.diag([1.0, -1.0, -1.0, 1.0])
# Cycles' glass refracts without the 1/eta^2 radiance scaling of Mitsuba's Radiance mode (its
# transmission throughput is 1 - F, smooth or rough): Cycles' camera paths carry Mitsuba's
# *Importance*-mode BSDFs, the only mode-dependent factor of Mitsuba's dielectrics.  Particles
# traced from the lights (photons) need the adjoint of that, which is Mitsuba's Radiance mode.
CAMERA_PATH_MODE = mi.TransportMode.Importance
LIGHT_PATH_MODE = mi.TransportMode.Radiance
assert (normalmap.CAMERA_MODE, normalmap.PHOTON_MODE) == (CAMERA_PATH_MODE, LIGHT_PATH_MODE)
# Id suffix of a light shape that camera rays do not see (Blender's ``visible_camera`` off): the
# tag travels with the Mitsuba scene, so ``mi.render`` with either integrator honours it.
CAMERA_HIDDEN = "_camera_hidden"
_SERIALS = itertools.count()


@dataclasses.dataclass
class LoadedScene:
    mi_scene: object          # mi.Scene
    package: sp.ScenePackage
    resolution: tuple         # (W, H) of the image: the camera's crop (render border), else its full frame
    max_depth: int            # Mitsuba max_depth = scene package max_path_length (segments)
    # Bounding-box diagonal of the geometry in Mitsuba units: what SPPM's radius is relative to.
    # 1.0 after normalisation (and for a scene without geometry).
    extent: float
    package_dir: pathlib.Path
    dropped_triangles: dict   # shape name -> degenerate triangles dropped
    scale: float = 1.0        # Mitsuba units per package unit (1 / the package's diagonal)
    center: tuple = (0.0, 0.0, 0.0)  # package point at the Mitsuba origin
    # Unique per load in this process: keys recorded kernels (dr.freeze) to this very scene,
    # where id() could be reused by a later scene once this one is freed.
    serial: int = dataclasses.field(default_factory=lambda: next(_SERIALS))
    full_resolution: tuple = None  # (W, H) of the full frame (SPPM's photon count follows it)

    def __post_init__(self):
        if self.full_resolution is None:
            self.full_resolution = tuple(self.resolution)


def load_scene(package_dir):
    """Load and validate a scene package and build its Mitsuba scene."""
    package_dir = pathlib.Path(package_dir)
    package = sp.load_package(package_dir)
    root = package.root
    dropped, meshes = {}, []
    for shape in package.shapes:
        mesh, n_dropped = world_mesh(root / shape.mesh, shape)
        if package.materials[shape.material].normal_mapped() and mesh.tangents is None:
            raise sp.ScenePackageError(f"{root / shape.mesh}: shape {shape.name!r} has a normal-mapped material "
                                       "but its mesh has no tangents")
        dropped[shape.name] = n_dropped
        if len(mesh.faces):
            meshes.append((shape, mesh))
    unit = UnitSize.of([m.positions for _, m in meshes])
    scene = {"type": "scene", "sensor": _sensor(package.camera, unit)}
    for i, (shape, mesh) in enumerate(meshes):
        material = package.materials[shape.material]
        mesh = dataclasses.replace(mesh, positions=unit.points(mesh.positions))
        for j, obj in enumerate(_shape_objects(shape, mesh, material, root)):
            scene[f"shape{i}_{j}"] = obj
    cones = [light for light in package.lights if light.type == "sun" and light.angle_deg > 0.0]
    for i, light in enumerate(package.lights):
        if not any(light is cone for cone in cones):
            scene[f"light{i}" + ("" if light.visible_camera else CAMERA_HIDDEN)] = _light(light, unit)
    world = None if package.world is None else _world(package.world, root)
    if cones:
        scene["world"] = _sky(world, cones)
    elif world is not None:
        scene["world"] = world
    mi_scene = mi.load_dict(scene)
    for emitter in mi_scene.emitters():
        if isinstance(emitter, SkyEmitter):
            emitter.set_bounds(mi_scene.bbox())
    return LoadedScene(mi_scene, package, package.camera.image_size(),
                       package.max_path_length, unit.extent, package_dir, dropped,
                       unit.scale, tuple(unit.center), full_resolution=tuple(package.camera.resolution))


def hidden_from_camera(scene, si):
    """Mask of the lanes of ``si`` that hit a light hidden from the camera.

    Cycles skips such a light on camera rays only (``PATH_RAY_CAMERA``: the first segment, which
    passes through other lights); after any reflection or refraction it is seen as usual.  The
    caller applies this to the camera segment.  One comparison per hidden light.
    """
    hidden = mi.Bool(False)
    for shape in scene.shapes():
        if shape.id().endswith(CAMERA_HIDDEN):
            hidden |= si.shape == mi.ShapePtr(shape)
    return hidden


def partly_transparent(scene):
    """Whether a shape of the scene has a ``mask`` BSDF (a material's ``opacity``): a Null lobe
    beside others, which the tracers choose with ``transparent_choice``."""
    others = int(mi.BSDFFlags.Smooth | mi.BSDFFlags.DeltaReflection | mi.BSDFFlags.DeltaTransmission)
    flags = [int(shape.bsdf().flags()) for shape in scene.shapes()]
    return any(f & int(mi.BSDFFlags.Null) and f & others for f in flags)


def transparent_choice(bsdf, si, u, active):
    """Cycles' transparent part of a surface, chosen before its lobes: ``(passing, weight, rest)``.

    A surface of null transmission ``N`` (1 for a ``null`` light object, 1 - opacity for a ``mask``,
    0 otherwise) is passed with probability ``P = mean(N)`` (``u < P``), with weight ``N / P``; in
    the other lanes it is a vertex of the mask's nested BSDF: the mask's ``eval`` is ``rest = 1 - P``
    times the nested one (divide it by ``rest``), its ``sample``, given ``sample1 x rest``, samples
    the nested BSDF with the nested weight, and its ``pdf`` and the sample's ``pdf`` are both
    ``rest`` x the nested pdf (Mitsuba 3.9's ``mask``): leave them so, since MIS needs the same
    density on both sides (dividing only one lost 10% of a panel's light beside a lamp).  A pass is
    no scattering vertex: it adds no Heckbert letter and no path length, as Cycles' transparent
    bounces do not (they have their own limit, ``transparent_max_bounces``).
    """
    null = bsdf.eval_null_transmission(si, active)
    p = dr.mean(null)
    passing = active & (u < p)
    return passing, null / dr.select(p > 0.0, p, 1.0), 1.0 - p


# ---------------------------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------------------------
def _mi_mesh(name, mesh, bsdf, emitter=None):
    if mesh.tangents is not None and mesh.normals is None:
        mesh = _per_triangle_corner(mesh)
    props = mi.Properties()
    props["bsdf"] = bsdf
    if emitter is not None:
        props["emitter"] = emitter
    out = mi.Mesh(name, len(mesh.positions), len(mesh.faces), props,
                  mesh.normals is not None, mesh.uvs is not None)
    params = mi.traverse(out)
    params["vertex_positions"] = mesh.positions.astype(np.float32).ravel()
    params["faces"] = mesh.faces.astype(np.uint32).ravel()
    if mesh.normals is not None:
        params["vertex_normals"] = mesh.normals.astype(np.float32).ravel()
    if mesh.uvs is not None:
        params["vertex_texcoords"] = mesh.uvs.astype(np.float32).ravel()
    params.update()
    if mesh.tangents is not None:
        _add_tangent_frames(out, mesh)
    return out


def _per_triangle_corner(mesh):
    """The mesh with one vertex per triangle corner: a flat normal-mapped face's corners then carry
    its own geometric normal (a quad's two triangles share corners, and need not be coplanar)."""
    corners = mesh.faces.ravel()
    rows = [None if a is None else a[corners] for a in (mesh.normals, mesh.uvs, mesh.tangents)]
    return dataclasses.replace(mesh, positions=mesh.positions[corners],
                               faces=np.arange(len(corners), dtype=mesh.faces.dtype).reshape(-1, 3),
                               normals=rows[0], uvs=rows[1], tangents=rows[2])


def _add_tangent_frames(out, mesh):
    """The attributes ``normalmap.py`` interpolates: unit tangents, bitangent signs, and the unit
    normal of each vertex (a smooth mesh's vertex normals; a flat one's triangle normals)."""
    normals = mesh.normals
    if normals is None:   # one vertex per triangle corner (_per_triangle_corner)
        tri = mesh.positions[mesh.faces]
        face = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals = np.zeros_like(mesh.positions)
        normals[mesh.faces] = (face / np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-300))[:, None]
    for name, values in ((normalmap.TANGENT, mesh.tangents[:, :3]), (normalmap.SIGN, mesh.tangents[:, 3]),
                         (normalmap.NORMAL, normals)):
        values = np.asarray(values, np.float32)
        out.add_attribute(name, values.shape[1] if values.ndim == 2 else 1, mi.Float(values.ravel()))


def _shape_objects(shape, mesh, material, root):
    """The Mitsuba meshes of one package shape (two for a two-sided emitter).

    An ``emission`` absorbs everything (a black BSDF); an emitting ``principled`` also reflects, and
    both copies wear its two-sided BSDF, so a ray from either side meets the copy facing it, which
    emits towards it and reflects it.
    """
    if not material.emits():
        return [_mi_mesh(shape.name, mesh, mi.load_dict(_bsdf(material, root)))]
    if material.type == "emission":
        bsdf = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": 0.0}}
    else:
        bsdf = _bsdf(material, root)
    front = _mi_mesh(shape.name, mesh, mi.load_dict(bsdf), _area(material.radiance))
    if not material.two_sided:
        return [front]
    back = flipped_behind(mesh, EMITTER_OFFSET)  # the mesh is at unit size
    return [front, _mi_mesh(f"{shape.name}.back", back, mi.load_dict(bsdf), _area(material.radiance))]


# ---------------------------------------------------------------------------------------------
# Materials, lights, camera, world
# ---------------------------------------------------------------------------------------------
def _rgb(value):
    return {"type": "rgb", "value": [float(c) for c in value]}


def _roughness(value, root):
    """A roughness: a float, or an ``autoblend_image`` whose luminance (``eval_1``) is the roughness."""
    return _color(value, root) if isinstance(value, sp.Texture) else value


def _color(value, root):
    if isinstance(value, sp.Texture):
        texture = {"type": "autoblend_image", "filename": str(root / value.path), "colorspace": value.colorspace,
                   "interpolation": value.interpolation}
        if value.channel != "color":  # an Image Texture's Alpha output (a mask's opacity)
            texture["channel"] = value.channel
        if value.matrix is not None:
            rows = [[float(x) for x in row] + [0.0] for row in value.matrix]
            texture["matrix"] = mi.ScalarTransform4f(rows + [[0.0, 0.0, 0.0, 1.0]])
        return texture
    return _rgb(value)


def _bsdf(material, root):
    if material.opacity is not None:  # Principled Alpha: Mitsuba's mask (the tracers: transparent_choice)
        opacity = material.opacity
        # A textured opacity varies over the surface: transparent_choice and the shadow transmission
        # read it at each hit (``eval_null_transmission``), so passes and shadows follow the texels.
        return {"type": "mask", "opacity": _color(opacity, root) if isinstance(opacity, sp.Texture) else float(opacity),
                "bsdf": _bsdf(dataclasses.replace(material, opacity=None), root)}
    if material.type == "mix":  # Cycles' Mix Shader: the same weighted sum, one side sampled by weight
        factor = material.factor
        weight = _color(factor, root) if isinstance(factor, sp.Texture) else float(factor)
        return {"type": "blendbsdf", "weight": weight,
                "bsdf_0": _bsdf(material.layers[0], root), "bsdf_1": _bsdf(material.layers[1], root)}
    if material.type == "add":  # Cycles' Add Shader: the plain sum (add.py; Mitsuba has no additive BSDF)
        return {"type": "autoblend_add", "bsdf_0": _bsdf(material.layers[0], root),
                "bsdf_1": _bsdf(material.layers[1], root)}
    if material.normal_map is not None:  # Cycles' tangent-space Normal Map (normalmap.py)
        normal_map = material.normal_map
        return {"type": "autoblend_normalmap", "bsdf": _bsdf(dataclasses.replace(material, normal_map=None), root),
                "normal_map": _color(normal_map.texture, root), "strength": float(normal_map.strength),
                "lobe": "diffuse" if material.type == "diffuse" else "specular"}
    color = _color(material.color, root)
    if material.type == "diffuse":
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": color}}
    if material.type == "principled":
        return {"type": "autoblend_principled", "base_color": color, "metallic": material.metallic,
                "roughness": _roughness(material.roughness, root), "ior": material.ior,
                "specular_ior_level": material.specular_ior_level,
                "specular_tint": mi.ScalarColor3f(*material.specular_tint),
                "multiscatter": material.multiscatter, "diffuse_roughness": material.diffuse_roughness,
                "coat_weight": material.coat_weight, "coat_roughness": material.coat_roughness,
                "coat_ior": material.coat_ior, "coat_tint": mi.ScalarColor3f(*material.coat_tint)}
    # A dielectric's reflection tint: a Glass node's Color, a Principled glass' white.
    reflection = None if material.reflection_color is None else _color(material.reflection_color, root)
    if material.rough():  # rough Glossy or Glass: Cycles' GGX closures (microfacet.py)
        return {"type": "autoblend_microfacet", "color": color, "roughness": _roughness(material.roughness, root),
                "ior": material.ior if material.type == "dielectric" else 0.0,
                "multiscatter": material.multiscatter, **({"reflection_color": reflection} if reflection else {})}
    if material.type == "conductor":
        return {"type": "twosided", "bsdf": {"type": "conductor", "material": "none",
                                             "specular_reflectance": color}}
    return {"type": "dielectric", "int_ior": material.ior, "ext_ior": 1.0,
            "specular_reflectance": reflection or _color(material.color, root), "specular_transmittance": color}


def _area(radiance):
    return mi.load_dict({"type": "area", "radiance": _rgb(radiance)})


def _light(light, unit):
    m = unit.matrix(light.to_world)
    if light.type == "point":
        return {"type": "point", "position": unit.points(light.position).tolist(),
                "intensity": _rgb(unit.intensity(light.intensity))}
    if light.type == "sun":  # angle 0: parallel light, whose irradiance does not depend on the scene's size
        return {"type": "directional", "direction": list(light.direction), "irradiance": _rgb(light.irradiance)}
    if light.type == "sphere":
        return {"type": "sphere", "center": unit.points(light.position).tolist(),
                "radius": light.radius * unit.scale, "bsdf": {"type": "null"},
                "emitter": {"type": "area", "radiance": _rgb(light.radiance)}}
    if light.type in ("spot", "spot_sphere"):
        origin, forward, up = m[:3, 3], -m[:3, 2], m[:3, 1]
        cone = {"cutoff_angle": light.cutoff_deg, "beam_width": light.beam_width_deg,
                "to_world": mi.ScalarTransform4f().look_at(origin, origin + forward, up)}
        if light.type == "spot":
            return {"type": "autoblend_spot", "intensity": mi.ScalarColor3f(*unit.intensity(light.intensity)), **cone}
        radius = light.radius * unit.scale
        return {"type": "sphere", "center": origin.tolist(), "radius": radius, "bsdf": {"type": "null"},
                "emitter": {"type": "autoblend_spot_sphere", "radius": radius,
                            "radiance": mi.ScalarColor3f(*light.radiance), **cone}}
    half = np.array(light.size, dtype=np.float64) / 2.0
    sx, sy = (half[0], half[1]) if light.shape == "rectangle" else (half[0], half[0])
    to_world = m @ np.diag([sx, sy, 1.0, 1.0]) @ FLIP_Z
    return {"type": light.shape, "to_world": mi.ScalarTransform4f(to_world.tolist()),
            "bsdf": {"type": "null"}, "emitter": {"type": "area", "radiance": _rgb(light.radiance)}}


def _sensor(cam, unit):
    m = unit.matrix(cam.to_world)
    origin, forward, up = m[:3, 3], -m[:3, 2], m[:3, 1]
    width, height = cam.resolution
    film = {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}, "pixel_format": "rgb"}
    if cam.crop is not None:
        # Mitsuba's crop window, like the render border, keeps the full frame's projection.
        film.update(crop_offset_x=cam.crop[0], crop_offset_y=cam.crop[1], crop_width=cam.crop[2],
                    crop_height=cam.crop[3])
    look_at = mi.ScalarTransform4f().look_at(origin, origin + forward, up)
    common = {"near_clip": cam.near * unit.scale, "far_clip": cam.far * unit.scale, "film": film,
              "sampler": {"type": "independent", "sample_count": 1}}
    if cam.type == "orthographic":
        return {"type": "autoblend_ortho", "width": _ortho_width(cam) * unit.scale, "to_world": look_at, **common}
    lens = {} if cam.aperture_radius <= 0.0 else {
        "type": "autoblend_thinlens", "aperture_radius": cam.aperture_radius * unit.scale,
        "focus_distance": cam.focus_distance * unit.scale}
    return {"type": "perspective", "fov": cam.fov_deg, "fov_axis": cam.fov_axis, **lens, **common,
            "to_world": look_at}


def _ortho_width(cam):
    """The full frame's view width in scene units: Blender's ``ortho_scale`` spans the sensor-fit
    axis (AUTO: the larger side)."""
    width, height = cam.resolution
    axis = cam.fov_axis if cam.fov_axis != "larger" else ("x" if width >= height else "y")
    return cam.ortho_scale * (1.0 if axis == "x" else width / height)


def _world(world, root):
    if world.type == "constant":
        return {"type": "constant", "radiance": _rgb(world.radiance)}
    return {"type": "envmap", "bitmap": _blender_rows(root / world.texture),
            "scale": world.strength,
            "to_world": mi.ScalarTransform4f(np.asarray(world.to_world).tolist())}


def _sky(world, suns):
    """The world and the suns of angle > 0 as one environment emitter (``sky.py``): a sun is a cone of
    half-angle a of radiance irradiance / (pi sin^2 a) (Cycles' normalised distant light)."""
    props = {"type": "autoblend_sky", "suns": len(suns)}
    if world is not None:
        props["world"] = mi.load_dict(world)
        props["world_weight"] = _world_weight(world)
    for i, sun in enumerate(suns):
        half = np.radians(sun.angle_deg) / 2.0
        props[f"sun{i}_to"] = mi.ScalarVector3f(*(-np.asarray(sun.direction, dtype=np.float64)))
        props[f"sun{i}_cos"] = float(np.cos(half))
        props[f"sun{i}_radiance"] = mi.ScalarColor3f(*(np.asarray(sun.irradiance) / (np.pi * np.sin(half) ** 2)))
    return props


def _world_weight(world):
    """pi x the world's mean radiance (its irradiance, roughly): how often the sky samples it."""
    if world["type"] == "constant":
        return float(np.pi * max(world["radiance"]["value"]))
    rows = np.asarray(world["bitmap"], dtype=np.float64)
    return float(np.pi * world["scale"] * rows.reshape(-1, rows.shape[-1])[:, :3].mean(axis=0).max())


def _blender_rows(path):
    """The equirectangular map resampled so that Mitsuba's row lookup gives Blender's.

    Cycles interpolates rows centred at ``v H - 0.5`` (``v`` from the top) and wraps across the
    poles (within half a texel of a pole it blends the first and the last row: measured with a
    ramp map), Mitsuba's envmap at ``v (H' - 1)``.  With H' = 2H + 1 rows, Mitsuba's rows fall at
    v = j / 2H: the odd ones on Blender's texel centres (the texels themselves), the even ones
    half-way between (the mean of the two neighbours), the first and last on the poles (the mean
    of the first and last texel).  Both are linear between those points, so the lookups agree
    exactly; columns already agree ((i + 0.5) / W in both) and are kept.
    """
    rgb = mi.Bitmap(str(path)).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32,
                                       srgb_gamma=False)
    rows = np.asarray(rgb, dtype=np.float32)
    height = rows.shape[0]
    out = np.empty((2 * height + 1,) + rows.shape[1:], np.float32)
    out[1::2] = rows
    out[2:-1:2] = 0.5 * (rows[:-1] + rows[1:])
    out[0] = out[-1] = 0.5 * (rows[0] + rows[-1])
    return mi.Bitmap(out)
