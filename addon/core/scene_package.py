"""Scene package: the data classes, JSON read / write / validation and the PLY writer.

The add-on gathers a Blender scene into these plain data classes and writes them with
``write_package``; the trainer reads them back with ``load_package`` and builds a Mitsuba scene.
Every check lives in ``load_package`` (``write_package`` writes into a temporary folder, loads it
back and only then renames it into place), so a package on disk is valid or absent, and an error
always names the file and the entry (camera / material / shape / light / world) at fault.
The format itself is described in ``SCENE_PACKAGE.md`` next to this file.
"""

import json
import math
import os
import pathlib
import re
import shutil
import tempfile
from dataclasses import dataclass, field

import numpy as np

from .atomic import atomic_path

FORMAT = "autoblend-scene"
VERSION = 13
# Versions this reader loads: 2 added the area lights' ``visible_camera`` (version 1: always true),
# 3 the ``principled`` material and ``sphere`` lights, 4 ``multiscatter`` on ``conductor`` and
# ``dielectric`` (before: always GGX) and the camera's ``aperture_radius`` / ``focus_distance``,
# 5 the camera's ``crop`` (render border), the orthographic camera, ``sun`` lights, the
# dielectric's ``reflection_color`` and the ``mix`` material, 6 the ``add`` material, 7
# ``spot_sphere`` lights (a spot of radius > 0), 8 the ``principled`` material's emission
# (``radiance``) and coat, 9 a material's ``opacity`` (the Principled BSDF's Alpha), 10 the texture's
# ``matrix`` (linear colour spaces of other primaries) and ``interpolation``, 11 an ``opacity`` that
# is a texture's ``channel`` ``alpha`` (a Principled Alpha linked to an Image Texture's Alpha), 12
# a texture as a ``conductor`` / ``dielectric`` / ``principled`` ``roughness``, 13 a material's
# ``normal_map`` and the meshes' tangents (PLY ``tx ty tz ts``).
READABLE_VERSIONS = tuple(range(1, VERSION + 1))
SCENE_FILE = "scene.json"
MESH_DIR = "meshes"
# A GGX lobe with alpha = roughness**2 below this is sampled as a delta lobe (an S vertex): a
# near-delta microfacet lobe has a pdf too peaked to sample or evaluate stably in float32.
SMOOTH_ALPHA = 1e-3
MAX_PATH_LENGTH_RANGE = (1, 24)
MATERIAL_TYPES = ("diffuse", "conductor", "dielectric", "emission", "principled", "mix", "add")
# Materials made of two ``layers`` (Blender's Mix and Add Shaders), and how deep they may nest in
# one another: a deeper tree is refused (a cycle cannot be written, a typo can).
COMBINED_TYPES = ("mix", "add")
MAX_MIX_DEPTH = 4
LIGHT_TYPES = ("area", "point", "spot", "sphere", "spot_sphere", "sun")
# The light of radius 0 that a light with a radius becomes.
_POINT_LIKE = {"sphere": "point", "spot_sphere": "spot"}
AREA_SHAPES = ("rectangle", "disk")
WORLD_TYPES = ("constant", "envmap")
FOV_AXES = ("x", "y", "larger")
CAMERA_TYPES = ("perspective", "orthographic")
COLORSPACES = ("srgb", "linear")
INTERPOLATIONS = ("linear", "closest")
# Film size limit: 2**27 pixels (e.g. 16384 x 8192) is 1.5 GB per float32 RGB buffer, and a
# renderer keeps several; larger films fail in the allocator mid-render instead of here.
MAX_PIXELS = 2 ** 27
# Largest magnitude of a transform entry: a scale beyond it overflows float32 geometry (1e200 made
# a mesh vanish silently), while a kilometre-sized scene in millimetres is still only 1e6.
MAX_MATRIX_ENTRY = 1e12
IDENTITY = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


class ScenePackageError(ValueError):
    """A scene package that cannot be read or rendered; the message names the file and the entry."""


# ---------------------------------------------------------------------------------------------
# Data classes (what the add-on gathers, what the trainer reads)
# ---------------------------------------------------------------------------------------------
@dataclass
class Texture:
    path: str                      # relative to the package folder
    colorspace: str = "srgb"       # "srgb" (decoded after the lookup) or "linear" (used as stored)
    # 3x3 (rows) to scene linear Rec.709, applied to the looked-up (decoded) RGB: an image in a linear
    # colour space of other primaries (ACEScg, Linear Rec.2020...); None: the identity.
    matrix: object = None
    interpolation: str = "linear"  # Blender's Linear (bilinear) or Closest (one texel)
    # "color": the node's Color output; "alpha": its Alpha output (the stored alpha, ``linear``, no
    # matrix), only as a material's ``opacity``.
    channel: str = "color"

    def to_dict(self):
        return {"texture": self.path, "colorspace": self.colorspace,
                **({} if self.matrix is None else {"matrix": [[float(x) for x in row] for row in self.matrix]}),
                **({} if self.interpolation == "linear" else {"interpolation": self.interpolation}),
                **({} if self.channel == "color" else {"channel": self.channel})}


@dataclass
class NormalMap:
    """Blender's Normal Map node in tangent space (Cycles' ``svm_node_normal_map``): the texture's RGB
    is a tangent-space normal (2 x colour - 1) in the frame of the mesh's MikkTSpace tangents, of the
    UV map the mesh carries (``MeshData.tangents``)."""
    texture: Texture
    strength: float = 1.0

    def to_dict(self):
        return {"texture": self.texture.to_dict(), "strength": float(self.strength)}


@dataclass
class Camera:
    to_world: tuple
    fov_deg: float
    resolution: tuple              # (width, height)
    fov_axis: str = "larger"
    near: float = 0.01
    far: float = 1000.0
    # Depth of field (Cycles' thin lens): radius of the circular aperture (0: a pinhole) and the
    # distance of the plane in focus along the view axis, both in scene units.
    aperture_radius: float = 0.0
    focus_distance: float = 1.0
    # Render border: the rendered window (x, y, width, height) in pixels of the full frame
    # ``resolution``, x from the left, y from the top; None renders the full frame.
    crop: object = None
    # "orthographic": parallel rays, ``ortho_scale`` scene units across the ``fov_axis``
    # (``fov_deg`` is then unused).
    type: str = "perspective"
    ortho_scale: float = 1.0

    def image_size(self):
        """(width, height) of the rendered image: the crop's, else the full frame's."""
        return tuple(self.crop[2:]) if self.crop is not None else tuple(self.resolution)


@dataclass
class Material:
    type: str
    color: object = (0.8, 0.8, 0.8)    # RGB triple or Texture
    # A float, or (conductor, dielectric, principled) a Texture whose luminance is the roughness per lookup, every
    # texel of which the exporter checked is at least sqrt(SMOOTH_ALPHA): a rough (non-delta) lobe.
    roughness: object = 0.0
    ior: float = 1.5
    radiance: tuple = (0.0, 0.0, 0.0)   # emission; a principled's: Emission Color x Strength, two-sided
    two_sided: bool = True
    # Principled BSDF (Cycles' closures; trainer/render/mitsuba/principled.py): ``color`` is the
    # Base Color, ``ior`` the IOR.
    metallic: float = 0.0
    specular_ior_level: float = 0.5
    specular_tint: tuple = (1.0, 1.0, 1.0)
    multiscatter: bool = True       # Multiscatter GGX (Blender's default distribution) or GGX
    diffuse_roughness: float = 0.0  # Oren-Nayar sigma of the diffuse base (0: Lambert)
    # Principled coat: a dielectric GGX lobe of IOR ``coat_ior`` on top, the layers below
    # attenuated by its albedo and by ``coat_tint`` (Cycles' closure; weight 0: no coat).
    coat_weight: float = 0.0
    coat_roughness: float = 0.03
    coat_ior: float = 1.5
    coat_tint: tuple = (1.0, 1.0, 1.0)
    # Dielectric: the tint of the reflection, when it is not ``color`` (the transmission's): a
    # Principled BSDF's glass reflects white and tints what it transmits (a Glass node tints both).
    reflection_color: object = None
    # Mix Shader: (1 - factor) x layers[0] + factor x layers[1]; ``factor`` in [0, 1] or a Texture
    # (its luminance, as Cycles converts a colour to a float).  Add Shader: layers[0] + layers[1].
    factor: object = 0.5
    layers: tuple = ()
    # The Principled BSDF's Alpha < 1: the surface is (1 - opacity) x transparent + opacity x the
    # material (Cycles' transparent closure; a pass through it is no vertex).  None is opaque (1); a
    # Texture of ``channel`` "alpha" is an Image Texture's Alpha output.
    # Only on a whole material, not inside a mix or add, and not on one that emits.
    opacity: object = None
    # A ``NormalMap`` perturbing the shading normal of a diffuse, conductor or dielectric (None: none).
    normal_map: object = None

    def alpha(self):
        """GGX alpha of a constant roughness' lobe, 0 for a smooth (delta) one (see SMOOTH_ALPHA)."""
        a = float(self.roughness) ** 2
        return 0.0 if a < SMOOTH_ALPHA else a

    def rough(self):
        """Whether the conductor / dielectric lobe is a GGX lobe (non-delta): a textured roughness is."""
        return isinstance(self.roughness, Texture) or self.alpha() > 0.0

    def delta(self):
        """Whether every lobe is delta (a smooth mirror or glass, or a mix or sum of such)."""
        if self.type in COMBINED_TYPES:
            return all(layer.delta() for layer in self.layers)
        return self.type in ("conductor", "dielectric") and not self.rough()

    def emits(self):
        """Whether the surface emits light (an ``emission``, or a principled with a radiance)."""
        return self.type == "emission" or (self.type == "principled" and max(self.radiance) > 0.0)

    def textured(self):
        """Whether an image texture drives any of its inputs (the mesh then needs UVs)."""
        values = (self.color, self.factor, self.reflection_color, self.opacity, self.roughness)
        return any(isinstance(v, Texture) for v in values) or self.normal_mapped() or \
            any(layer.textured() for layer in self.layers)

    def normal_mapped(self):
        """Whether it or a layer has a normal map (the mesh then needs tangents)."""
        return self.normal_map is not None or any(layer.normal_mapped() for layer in self.layers)


# The JSON keys each material type carries besides "type" (``opacity`` only when it is not None).
MATERIAL_KEYS = {
    "diffuse": ("color", "opacity", "normal_map"),
    "conductor": ("color", "roughness", "multiscatter", "opacity", "normal_map"),
    "dielectric": ("color", "ior", "roughness", "multiscatter", "reflection_color", "opacity", "normal_map"),
    "emission": ("radiance", "two_sided"),
    "principled": ("color", "roughness", "ior", "metallic", "specular_ior_level", "specular_tint",
                   "multiscatter", "diffuse_roughness", "radiance", "coat_weight", "coat_roughness", "coat_ior",
                   "coat_tint", "opacity"),
    "mix": ("factor", "layers", "opacity"),
    "add": ("layers", "opacity"),
}


@dataclass
class Shape:
    name: str
    mesh: str                      # relative path of the PLY file
    material: str
    to_world: tuple = IDENTITY


@dataclass
class Light:
    type: str
    name: str
    to_world: tuple = IDENTITY
    shape: str = "rectangle"
    size: tuple = (1.0, 1.0)       # rectangle: (x, y); disk: (diameter,)
    radiance: tuple = (1.0, 1.0, 1.0)
    position: tuple = (0.0, 0.0, 0.0)
    intensity: tuple = (1.0, 1.0, 1.0)
    cutoff_deg: float = 30.0
    beam_width_deg: float = 25.0
    radius: float = 0.0            # sphere and spot_sphere lights
    direction: tuple = (0.0, 0.0, -1.0)   # sun: the direction its light travels (unit vector)
    irradiance: tuple = (1.0, 1.0, 1.0)   # sun: W/m^2 on a surface facing it
    angle_deg: float = 0.0                # sun: the full angle of its disk (0: parallel light)
    visible_camera: bool = True    # area, sphere and spot_sphere lights: seen by camera rays (Blender's ray visibility)

    def area(self):
        """World-space area of an area light (its to_world may scale it)."""
        m = np.asarray(self.to_world, dtype=np.float64)[:3, :3]
        if self.shape == "disk":
            d = float(self.size[0])
            return math.pi * d * d / 4.0 * float(np.linalg.norm(np.cross(m[:, 0], m[:, 1])))
        sx, sy = (float(s) for s in self.size)
        return float(np.linalg.norm(np.cross(m[:, 0] * sx, m[:, 1] * sy)))


LIGHT_KEYS = {
    "area": ("name", "to_world", "shape", "size", "radiance", "visible_camera"),
    "point": ("name", "position", "intensity"),
    "spot": ("name", "to_world", "intensity", "cutoff_deg", "beam_width_deg"),
    "sphere": ("name", "position", "radius", "radiance", "visible_camera"),
    "spot_sphere": ("name", "to_world", "radius", "radiance", "cutoff_deg", "beam_width_deg", "visible_camera"),
    "sun": ("name", "direction", "irradiance", "angle_deg"),
}


@dataclass
class World:
    type: str = "constant"
    radiance: tuple = (0.0, 0.0, 0.0)
    texture: str = ""
    strength: float = 1.0
    to_world: tuple = IDENTITY


WORLD_KEYS = {"constant": ("radiance",), "envmap": ("texture", "strength", "to_world")}


@dataclass
class ScenePackage:
    camera: Camera
    materials: dict = field(default_factory=dict)     # name -> Material
    shapes: list = field(default_factory=list)        # [Shape]
    lights: list = field(default_factory=list)        # [Light]
    world: object = None                              # World or None (black)
    max_path_length: int = 10
    filter: str = "box"
    filter_width: float = 1.0
    generator: str = "Auto-blend"
    source: str = ""
    root: object = None                               # folder it was loaded from (not serialised)


@dataclass
class MeshData:
    positions: np.ndarray           # (N, 3) float, object space
    faces: np.ndarray               # (M, 3) int, triangles
    normals: object = None          # (N, 3) float or None (flat shading)
    uvs: object = None              # (N, 2) float or None
    # (N, 4) float or None: MikkTSpace tangent (xyz, object space) and bitangent sign (w, +-1) of
    # the UV map, per vertex (the exporter splits vertices per face corner); for normal maps.
    tangents: object = None


# ---------------------------------------------------------------------------------------------
# Serialisation
# ---------------------------------------------------------------------------------------------
def to_dict(package):
    """The JSON-serialisable description of a package (the ``scene.json`` content)."""
    cam = package.camera
    return {
        "format": FORMAT,
        "version": VERSION,
        "generator": package.generator,
        "source": package.source,
        "camera": {"to_world": _matrix_list(cam.to_world), "fov_deg": float(cam.fov_deg),
                   "fov_axis": cam.fov_axis, "resolution": [int(v) for v in cam.resolution],
                   "near": float(cam.near), "far": float(cam.far),
                   "aperture_radius": float(cam.aperture_radius), "focus_distance": float(cam.focus_distance),
                   "type": cam.type, "ortho_scale": float(cam.ortho_scale),
                   **({} if cam.crop is None else {"crop": [int(v) for v in cam.crop]})},
        "film": {"filter": package.filter, "filter_width": float(package.filter_width)},
        "render": {"max_path_length": int(package.max_path_length)},
        "materials": {name: _entry_dict(m, MATERIAL_KEYS.get(m.type, ()))
                      for name, m in package.materials.items()},
        "shapes": [{"name": s.name, "mesh": s.mesh, "to_world": _matrix_list(s.to_world),
                    "material": s.material} for s in package.shapes],
        "lights": [_entry_dict(light, LIGHT_KEYS.get(light.type, ())) for light in package.lights],
        "world": None if package.world is None else _entry_dict(
            package.world, WORLD_KEYS.get(package.world.type, ())),
    }


def _entry_dict(obj, keys):
    out = {"type": obj.type}
    for key in keys:
        value = getattr(obj, key)
        if value is None:   # an optional key left at its default
            continue
        if key == "to_world":
            value = _matrix_list(value)
        elif key == "layers":
            value = [_entry_dict(layer, MATERIAL_KEYS[layer.type]) for layer in value]
        elif isinstance(value, (Texture, NormalMap)):
            value = value.to_dict()
        elif isinstance(value, (tuple, list, np.ndarray)):
            value = [float(v) for v in value]
        out[key] = value
    return out


def _matrix_list(m):
    return [[float(v) for v in row] for row in np.asarray(m, dtype=np.float64).reshape(4, 4)]


def mesh_path(name):
    """Package-relative PLY path for a mesh datablock name (characters unsafe in files replaced)."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", str(name)) or "_"
    return f"{MESH_DIR}/{safe}.ply"


def write_package(path, package, meshes, textures=None):
    """Write a package folder atomically: build it in a temporary sibling, validate, rename.

    ``meshes`` maps mesh names to MeshData, written to ``mesh_path(name)``; ``textures`` maps
    package-relative texture paths to existing image files to copy.  An existing package at
    ``path`` is replaced only once the new one has been written and validated.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        _write_files(tmp, package, meshes, textures or {})
        load_package(tmp)
        _replace_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _write_files(folder, package, meshes, textures):
    written = {}
    for name, mesh in meshes.items():
        rel = mesh_path(name)
        if rel in written:
            raise ScenePackageError(f"meshes {written[rel]!r} and {name!r} both map to file {rel}")
        written[rel] = name
        write_ply(folder / rel, mesh.positions, mesh.faces, mesh.normals, mesh.uvs, mesh.tangents)
    for rel, source in textures.items():
        target = folder / _inside(folder, rel, f"texture {rel!r}")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
    text = json.dumps(to_dict(package), indent=1)
    (folder / SCENE_FILE).write_text(text, encoding="utf-8")


def _replace_dir(new, path):
    if not path.exists():
        os.replace(new, path)
        return
    old = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
    os.replace(path, old / "pkg")
    os.replace(new, path)
    shutil.rmtree(old, ignore_errors=True)


def write_ply(path, positions, faces, normals=None, uvs=None, tangents=None):
    """Binary little-endian PLY of a triangle mesh, written atomically (temp file + rename)."""
    path = pathlib.Path(path)
    positions = np.asarray(positions, dtype=np.float32).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = len(positions)
    if len(faces) and (faces.min() < 0 or faces.max() >= n):
        raise ScenePackageError(f"{path}: face indices out of range 0..{n - 1}")
    columns = [("x", positions[:, 0]), ("y", positions[:, 1]), ("z", positions[:, 2])]
    for names, extra, width in ((("nx", "ny", "nz"), normals, 3), (("u", "v"), uvs, 2),
                                (("tx", "ty", "tz", "ts"), tangents, 4)):
        if extra is not None:
            extra = np.asarray(extra, dtype=np.float32).reshape(-1, width)
            if len(extra) != n:
                raise ScenePackageError(f"{path}: {len(extra)} {names[0]}... rows for {n} vertices")
            columns += [(c, extra[:, i]) for i, c in enumerate(names)]
    vertex = np.empty(n, dtype=[(c, "<f4") for c, _ in columns])
    for c, values in columns:
        vertex[c] = values
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = faces
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {c}" for c, _ in columns]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices",
               "end_header"]
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertex.tobytes())
        f.write(face.tobytes())


# ---------------------------------------------------------------------------------------------
# Loading and validation
# ---------------------------------------------------------------------------------------------
def load_package(path):
    """Read and validate a package folder (or its scene.json); raise ScenePackageError if bad."""
    path = pathlib.Path(path)
    root = path.parent if path.name == SCENE_FILE else path
    file = root / SCENE_FILE
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenePackageError(f"{file}: no scene description (not a scene package)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScenePackageError(f"{file}: cannot read JSON: {exc}") from None
    except RecursionError:
        raise ScenePackageError(f"{file}: cannot read JSON: nested too deeply") from None
    return _Reader(root, file).package(data)


class _Reader:
    """Turns the parsed JSON into data classes; every failure names the file and the entry."""

    def __init__(self, root, file):
        self.root = root
        self.file = file

    def fail(self, where, message):
        raise ScenePackageError(f"{self.file}: {where}: {message}")

    def package(self, data):
        self.obj(data, "top level", ("format", "version", "camera"),
                 ("generator", "source", "film", "render", "materials", "shapes", "lights",
                  "world"))
        if data["format"] != FORMAT:
            self.fail("format", f"expected {FORMAT!r}, got {data['format']!r}")
        if data["version"] not in READABLE_VERSIONS:
            self.fail("version",
                      f"unsupported version {data['version']!r} (this reader: {VERSION})")
        film = data.get("film") or {}
        self.obj(film, "film", (), ("filter", "filter_width"))
        if film.get("filter", "box") != "box" or self.number(film.get("filter_width", 1.0),
                                                              "film.filter_width") != 1.0:
            self.fail("film", "only a box filter of width 1 px is supported")
        render = data.get("render") or {}
        self.obj(render, "render", (), ("max_path_length",))
        max_len = self.integer(render.get("max_path_length", 10), "render.max_path_length",
                               *MAX_PATH_LENGTH_RANGE)
        raw_materials = self.obj(data.get("materials", {}), "materials", (), None)
        materials = {name: self.material_used(m, name, data.get("shapes"))
                     for name, m in raw_materials.items()}
        shapes = [self.shape(s, i, materials) for i, s in enumerate(self.array(
            data.get("shapes", []), "shapes"))]
        self.unique([s.name for s in shapes], "shape")
        lights = [self.light(x, i) for i, x in enumerate(self.array(data.get("lights", []),
                                                                    "lights"))]
        self.unique([x.name for x in lights], "light")
        world = data.get("world")
        return ScenePackage(
            camera=self.camera(data["camera"]), materials=materials, shapes=shapes, lights=lights,
            world=None if world is None else self.world(world), max_path_length=max_len,
            generator=str(data.get("generator", "")), source=str(data.get("source", "")),
            root=self.root)

    # --- entries -------------------------------------------------------------------------------
    def camera(self, d):
        self.obj(d, "camera", ("to_world", "fov_deg", "resolution"),
                 ("fov_axis", "near", "far", "aperture_radius", "focus_distance", "crop", "type", "ortho_scale"))
        m = self.matrix(d["to_world"], "camera.to_world")
        fov = self.number(d["fov_deg"], "camera.fov_deg")
        if not 0.0 < fov < 180.0:
            self.fail("camera.fov_deg", f"{fov} is not in (0, 180)")
        res = self.array(d["resolution"], "camera.resolution", 2)
        res = tuple(self.integer(v, "camera.resolution", 1, 1 << 16) for v in res)
        if res[0] * res[1] > MAX_PIXELS:
            self.fail("camera.resolution", f"{res[0]}x{res[1]} is {res[0] * res[1]} pixels, more than "
                                           f"the limit of {MAX_PIXELS} (2^27)")
        axis = self.choice(d.get("fov_axis", "larger"), FOV_AXES, "camera.fov_axis")
        near = self.number(d.get("near", 0.01), "camera.near")
        far = self.number(d.get("far", 1000.0), "camera.far")
        if not 0.0 < near < far:
            self.fail("camera", f"need 0 < near < far, got near={near}, far={far}")
        aperture = self.number(d.get("aperture_radius", 0.0), "camera.aperture_radius", 0.0)
        focus = self.number(d.get("focus_distance", 1.0), "camera.focus_distance", 0.0)
        if aperture > 0.0 and not focus > 0.0:
            self.fail("camera.focus_distance", f"{focus} must be > 0 with an aperture")
        kind = self.choice(d.get("type", "perspective"), CAMERA_TYPES, "camera.type")
        ortho_scale = self.number(d.get("ortho_scale", 1.0), "camera.ortho_scale", 0.0)
        if kind == "orthographic" and not ortho_scale > 0.0:
            self.fail("camera.ortho_scale", f"{ortho_scale} must be > 0")
        if kind == "orthographic" and aperture > 0.0:
            self.fail("camera", "an orthographic camera has no depth of field (aperture_radius must be 0)")
        crop = None if d.get("crop") is None else self.crop(d["crop"], res)
        return Camera(m, fov, res, axis, near, far, aperture, focus, crop, kind, ortho_scale)

    def crop(self, v, resolution):
        """``[x, y, width, height]``: a window of at least one pixel inside the full frame."""
        x, y, w, h = (self.integer(c, "camera.crop", 0, 1 << 16) for c in self.array(v, "camera.crop", 4))
        if w < 1 or h < 1 or x + w > resolution[0] or y + h > resolution[1]:
            self.fail("camera.crop", f"{[x, y, w, h]} is not a window of at least 1 x 1 pixels inside the "
                                     f"{resolution[0]}x{resolution[1]} frame")
        return (x, y, w, h)

    def material_used(self, d, name, shapes):
        """A material; its error also names the shapes that use it."""
        try:
            return self.material(d, f"material {name!r}")
        except ScenePackageError as err:
            shapes = shapes if isinstance(shapes, list) else ()
            users = [s.get("name") for s in shapes if isinstance(s, dict) and s.get("material") == name]
            if not users:
                raise
            used = ", ".join(map(repr, users))
            raise ScenePackageError(f"{err} (used by shape {used})") from None

    def material(self, d, where, depth=0):
        self.obj(d, where, ("type",), None)
        mtype = d["type"]
        if mtype not in MATERIAL_TYPES:
            self.fail(where, f"unsupported material type {mtype!r} (supported: "
                             f"{', '.join(MATERIAL_TYPES)})")
        self.obj(d, where, ("type",), MATERIAL_KEYS[mtype])
        m = Material(mtype)
        if "opacity" in d:
            m.opacity = self.opacity(d["opacity"], f"{where}.opacity")
        if mtype in COMBINED_TYPES:
            return self.combined(d, where, m, depth)
        if "color" in d:
            m.color = self.color(d["color"], f"{where}.color")
        if "roughness" in d:
            textured = isinstance(d["roughness"], dict) and mtype in ("conductor", "dielectric", "principled")
            m.roughness = self.texture(d["roughness"], f"{where}.roughness") if textured else \
                self.number(d["roughness"], f"{where}.roughness", 0.0, 1.0)
        if "ior" in d:
            m.ior = self.number(d["ior"], f"{where}.ior", 0.0)
            if m.ior <= 0.0 or m.ior == 1.0:
                # IOR 1 makes an interface that neither reflects nor refracts: an invisible
                # surface that still counts as an S vertex; refused rather than guessed at.
                self.fail(f"{where}.ior", f"{m.ior} must be > 0 and != 1 (IOR 1 is an "
                                          "invisible interface; remove the object instead)")
        if "radiance" in d:
            m.radiance = self.rgb(d["radiance"], f"{where}.radiance")
        if "two_sided" in d:
            m.two_sided = self.boolean(d["two_sided"], f"{where}.two_sided")
        if mtype in ("conductor", "dielectric"):
            m.multiscatter = self.boolean(d.get("multiscatter", False), f"{where}.multiscatter")
        if "reflection_color" in d:
            m.reflection_color = self.color(d["reflection_color"], f"{where}.reflection_color")
        if mtype == "principled":
            self.principled(d, where, m)
        if "normal_map" in d:
            m.normal_map = self.normal_map(d["normal_map"], f"{where}.normal_map")
        if m.opacity is not None and m.emits():
            # An emitter is two flipped copies (trainer/render/mitsuba/scene.py): a ray would pass
            # both, each with probability 1 - opacity.
            self.fail(f"{where}.opacity", "a partly transparent emitting material is not supported")
        return m

    def combined(self, d, where, m, depth):
        """A Mix Shader (with its ``factor``) or an Add Shader of two materials; SPPM gathers at the
        first vertex with a non-delta lobe, so both sides must be delta or both not
        (trainer/render/mitsuba/sppm.py)."""
        self.obj(d, where, ("type",) + tuple(k for k in MATERIAL_KEYS[m.type] if k != "opacity"), ("opacity",))
        if depth >= MAX_MIX_DEPTH:
            self.fail(where, f"mixes and adds nested deeper than {MAX_MIX_DEPTH}")
        if m.type == "mix":
            factor = d["factor"]
            m.factor = self.color(factor, f"{where}.factor") if isinstance(factor, dict) else \
                self.number(factor, f"{where}.factor", 0.0, 1.0)
        m.layers = tuple(self.material(layer, f"{where}.layers[{i}]", depth + 1)
                         for i, layer in enumerate(self.array(d["layers"], f"{where}.layers", 2)))
        verb, noun = ("mixes", "a mix") if m.type == "mix" else ("adds", "an add")
        if any(layer.emits() for layer in m.layers):
            self.fail(where, f"an emission inside {noun} is not supported")
        if any(layer.opacity is not None for layer in m.layers):
            # The tracers choose the transparent part before the lobes (trainer/render/mitsuba/scene.py,
            # ``transparent_choice``): only a whole material's opacity is a part they can choose.
            self.fail(where, f"an opacity (Alpha < 1) inside {noun} is not supported: only on the whole material")
        if m.layers[0].delta() != m.layers[1].delta():
            self.fail(where, f"{verb} a smooth (delta) lobe with a non-delta one: SPPM gathers at the first "
                             "non-delta vertex and would lose the delta lobe")
        return m

    def principled(self, d, where, m):
        """The Principled BSDF's own keys; its specular lobes must be rough (non-delta)."""
        m.metallic = self.number(d.get("metallic", 0.0), f"{where}.metallic", 0.0, 1.0)
        m.specular_ior_level = self.number(d.get("specular_ior_level", 0.5), f"{where}.specular_ior_level", 0.0)
        m.specular_tint = self.rgb(d.get("specular_tint", [1.0, 1.0, 1.0]), f"{where}.specular_tint")
        m.multiscatter = self.boolean(d.get("multiscatter", True), f"{where}.multiscatter")
        m.diffuse_roughness = self.number(d.get("diffuse_roughness", 0.0), f"{where}.diffuse_roughness", 0.0, 1.0)
        m.coat_weight = self.number(d.get("coat_weight", 0.0), f"{where}.coat_weight", 0.0, 1.0)
        m.coat_roughness = self.number(d.get("coat_roughness", 0.03), f"{where}.coat_roughness", 0.0, 1.0)
        m.coat_ior = self.number(d.get("coat_ior", 1.5), f"{where}.coat_ior", 0.0)
        m.coat_tint = self.rgb(d.get("coat_tint", [1.0, 1.0, 1.0]), f"{where}.coat_tint")
        if m.coat_weight > 0.0 and m.coat_ior <= 1.0:
            self.fail(f"{where}.coat_ior", f"{m.coat_ior} must be > 1 for a coat")
        if m.coat_weight > 0.0 and m.coat_roughness ** 2 < SMOOTH_ALPHA:
            # A delta coat over the rough or diffuse layers below: the same mix of lobes as below.
            self.fail(f"{where}.coat_roughness", f"{m.coat_roughness} is below {SMOOTH_ALPHA ** 0.5:.4f} "
                                                 f"(alpha {SMOOTH_ALPHA}): a smooth coat is not supported")
        if m.coat_weight > 0.0 and max(m.radiance) > 0.0:
            # Cycles attenuates the emission by the coat's albedo and tint for the view direction:
            # a view-dependent emitter, which Mitsuba's ``area`` emitter is not.
            self.fail(where, "emission under a coat is not supported (Cycles makes it view-dependent)")
        if m.ior <= 1.0:
            self.fail(f"{where}.ior", f"{m.ior} must be > 1 for a principled material")
        specular = m.metallic > 0.0 or m.specular_ior_level > 0.0
        if specular and not isinstance(m.roughness, Texture) and float(m.roughness) ** 2 < SMOOTH_ALPHA:
            # A delta specular layer over a diffuse base is a BSDF with delta and non-delta lobes,
            # which SPPM's visible points cannot gather (trainer/render/mitsuba/sppm.py).
            self.fail(f"{where}.roughness", f"{m.roughness} is below {SMOOTH_ALPHA ** 0.5:.4f} "
                                            f"(alpha {SMOOTH_ALPHA}): a smooth principled material is not supported")

    def shape(self, d, i, materials):
        where = f"shapes[{i}]"
        self.obj(d, where, ("name", "mesh", "material"), ("to_world",))
        where = f"shape {d['name']!r}"
        if not isinstance(d["material"], str) or d["material"] not in materials:
            self.fail(where, f"unknown material {d['material']!r}")
        self.file_exists(d["mesh"], f"{where}.mesh")
        m = self.matrix(d.get("to_world", IDENTITY), f"{where}.to_world")
        return Shape(str(d["name"]), d["mesh"], d["material"], m)

    def light(self, d, i):
        where = f"lights[{i}]"
        self.obj(d, where, ("type", "name"), None)
        where = f"light {d['name']!r}"
        ltype = self.choice(d["type"], LIGHT_TYPES, f"{where}.type")
        keys = LIGHT_KEYS[ltype]
        self.obj(d, where, ("type",) + tuple(k for k in keys if k != "visible_camera"), keys)
        light = Light(ltype, str(d["name"]))
        if ltype in ("point", "sphere"):
            light.position = tuple(self.number(v, f"{where}.position")
                                   for v in self.array(d["position"], f"{where}.position", 3))
        if ltype == "point":
            light.intensity = self.rgb(d["intensity"], f"{where}.intensity")
            return light
        if ltype == "sun":
            direction = np.array([self.number(v, f"{where}.direction")
                                  for v in self.array(d["direction"], f"{where}.direction", 3)])
            if not abs(np.linalg.norm(direction) - 1.0) < 1e-6:
                self.fail(f"{where}.direction", f"{direction.tolist()} is not a unit vector")
            light.direction = tuple(float(v) for v in direction)
            light.irradiance = self.rgb(d["irradiance"], f"{where}.irradiance")
            light.angle_deg = self.number(d["angle_deg"], f"{where}.angle_deg", 0.0, 179.0)
            return light
        if ltype in ("sphere", "spot_sphere"):
            light.radius = self.number(d["radius"], f"{where}.radius", 0.0)
            if not light.radius > 0.0:
                self.fail(f"{where}.radius", f"must be > 0 (a light of radius 0 is a {_POINT_LIKE[ltype]} light)")
            light.radiance = self.rgb(d["radiance"], f"{where}.radiance")
            light.visible_camera = self.boolean(d.get("visible_camera", True), f"{where}.visible_camera")
        if ltype == "sphere":
            return light
        light.to_world = self.matrix(d["to_world"], f"{where}.to_world")
        if ltype in ("spot", "spot_sphere"):
            if ltype == "spot":
                light.intensity = self.rgb(d["intensity"], f"{where}.intensity")
            light.cutoff_deg = self.number(d["cutoff_deg"], f"{where}.cutoff_deg", 0.0, 90.0)
            light.beam_width_deg = self.number(d["beam_width_deg"], f"{where}.beam_width_deg",
                                               0.0, light.cutoff_deg)
            if light.cutoff_deg <= 0.0:
                self.fail(f"{where}.cutoff_deg", "must be > 0")
            return light
        light.shape = self.choice(d["shape"], AREA_SHAPES, f"{where}.shape")
        size = self.array(d["size"], f"{where}.size", 2 if light.shape == "rectangle" else 1)
        light.size = tuple(self.number(v, f"{where}.size", 0.0) for v in size)
        light.radiance = self.rgb(d["radiance"], f"{where}.radiance")
        light.visible_camera = self.boolean(d.get("visible_camera", True), f"{where}.visible_camera")
        if not light.area() > 0.0:
            self.fail(where, f"zero-area {light.shape} light (size {list(light.size)})")
        return light

    def world(self, d):
        self.obj(d, "world", ("type",), None)
        wtype = self.choice(d["type"], WORLD_TYPES, "world.type")
        self.obj(d, "world", ("type",) + WORLD_KEYS[wtype], ())
        if wtype == "constant":
            return World(wtype, radiance=self.rgb(d["radiance"], "world.radiance"))
        self.file_exists(d["texture"], "world.texture")
        return World(wtype, texture=d["texture"],
                     strength=self.number(d["strength"], "world.strength", 0.0),
                     to_world=self.matrix(d["to_world"], "world.to_world"))

    # --- values --------------------------------------------------------------------------------
    def obj(self, d, where, required, optional):
        """Check a JSON object's keys; ``optional=None`` allows any further key."""
        if not isinstance(d, dict):
            self.fail(where, f"expected an object, got {type(d).__name__}")
        missing = [k for k in required if k not in d]
        if missing:
            self.fail(where, f"missing key(s) {', '.join(missing)}")
        if optional is not None:
            unknown = sorted(set(d) - set(required) - set(optional))
            if unknown:
                self.fail(where, f"unknown key(s) {', '.join(unknown)}")
        return d

    def array(self, v, where, length=None):
        if not isinstance(v, list) or (length is not None and len(v) != length):
            self.fail(where, f"expected a list{'' if length is None else f' of {length}'}, "
                             f"got {v!r}")
        return v

    def number(self, v, where, lo=-math.inf, hi=math.inf):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(where, f"expected a number, got {v!r}")
        if not math.isfinite(v):
            self.fail(where, f"non-finite number {v!r}")
        if not lo <= v <= hi:
            self.fail(where, f"{v} is outside [{lo}, {hi}]")
        return float(v)

    def integer(self, v, where, lo, hi):
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(where, f"expected an integer, got {v!r}")
        if not lo <= v <= hi:
            self.fail(where, f"{v} is outside [{lo}, {hi}]")
        return v

    def choice(self, v, options, where):
        if v not in options:
            self.fail(where, f"unsupported value {v!r} (supported: {', '.join(options)})")
        return v

    def boolean(self, v, where):
        if not isinstance(v, bool):
            self.fail(where, "must be true or false")
        return v

    def rgb(self, v, where):
        return tuple(self.number(c, where, 0.0) for c in self.array(v, where, 3))

    def opacity(self, v, where):
        """A number in [0, 1], or a texture's alpha channel (used as stored: ``linear``, no matrix)."""
        if not isinstance(v, dict):
            return self.number(v, where, 0.0, 1.0)
        texture = self.texture(v, where, "alpha")
        if texture.colorspace != "linear" or texture.matrix is not None:
            self.fail(where, "an alpha channel is used as stored: colorspace must be linear, with no matrix")
        return texture

    def normal_map(self, v, where):
        self.obj(v, where, ("texture", "strength"), ())
        return NormalMap(self.texture(v["texture"], f"{where}.texture"),
                         self.number(v["strength"], f"{where}.strength", 0.0))

    def color(self, v, where):
        return self.texture(v, where) if isinstance(v, dict) else self.rgb(v, where)

    def texture(self, v, where, channel="color"):
        """A texture; ``channel`` is the one texture channel allowed there."""
        self.obj(v, where, ("texture",), ("colorspace", "matrix", "interpolation", "channel"))
        if v.get("channel", "color") != channel:
            self.fail(f"{where}.channel", f"{v.get('channel')!r} is not supported here (only {channel!r})")
        self.file_exists(v["texture"], f"{where}.texture")
        matrix = v.get("matrix")
        if matrix is not None:
            matrix = tuple(tuple(self.number(x, f"{where}.matrix") for x in self.array(row, f"{where}.matrix", 3))
                           for row in self.array(matrix, f"{where}.matrix", 3))
        return Texture(v["texture"], self.choice(v.get("colorspace", "srgb"), COLORSPACES, f"{where}.colorspace"),
                       matrix, self.choice(v.get("interpolation", "linear"), INTERPOLATIONS, f"{where}.interpolation"),
                       channel)

    def matrix(self, v, where):
        rows = self.array(v, where, 4)
        m = np.array([[self.number(x, where, -MAX_MATRIX_ENTRY, MAX_MATRIX_ENTRY)
                       for x in self.array(r, where, 4)] for r in rows])
        if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0)):
            self.fail(where, f"last row must be [0, 0, 0, 1] (affine), got {m[3].tolist()}")
        lin = m[:3, :3]
        scale = float(np.abs(lin).max())
        if scale == 0.0 or abs(np.linalg.det(lin / scale)) < 1e-9:
            self.fail(where, "singular transform (zero scale or collapsed axis)")
        return tuple(tuple(float(x) for x in row) for row in m)

    def file_exists(self, rel, where):
        if not isinstance(rel, str):
            self.fail(where, f"expected a relative path, got {rel!r}")
        target = self.root / _inside(self.root, rel, f"{self.file}: {where}")
        try:
            found = target.is_file()
        except OSError as err:  # a name the file system cannot look up (too long...)
            self.fail(where, f"unusable file name {rel[:80]!r}: {err.strerror or err}")
        if not found:
            self.fail(where, f"missing file {rel!r} (looked for {target})")
        # No symlink step below the package folder: a package must not read files from elsewhere.
        resolved = os.path.realpath(target)
        if resolved != os.path.join(os.path.realpath(self.root), *pathlib.PurePosixPath(rel).parts):
            self.fail(where, f"{rel!r} is a symlink or lies in a symlinked folder (resolves to {resolved}); "
                             f"copy the file into the package")

    def unique(self, names, kind):
        seen = set()
        for name in names:
            if name in seen:
                self.fail(f"{kind} {name!r}", f"duplicate {kind} name")
            seen.add(name)


def _inside(root, rel, where):
    """``rel`` as a path that stays inside ``root`` (no absolute paths, no '..')."""
    p = pathlib.PurePosixPath(rel)
    if p.is_absolute() or ".." in p.parts or not p.parts or "\0" in rel:
        raise ScenePackageError(f"{where}: path {rel!r} must be relative and stay inside {root}")
    return pathlib.Path(*p.parts)

