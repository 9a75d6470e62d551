"""Scene package -> Mitsuba 3 scene, with the Cycles -> Mitsuba conversions of NOTES.md.

Meshes are read with trimesh, degenerate triangles dropped, and placed in world space here (so
the scene's bounding box and the emitter offsets below are world-space facts).  Conversions:
opaque BSDFs inside ``twosided``; GGX with ``alpha = roughness**2`` and smooth below
``SMOOTH_ALPHA``; light objects are one-sided emitters with a ``null`` BSDF (they do not block
camera or BSDF rays; see the tracer for shadow rays); an emissive mesh emits from both sides as
two copies, the second flipped and moved behind the first by a tiny world-space offset, because a
Mitsuba ``area`` emitter emits from its front side only.
"""

import dataclasses
import itertools
import pathlib

import mitsuba as mi
import numpy as np
import trimesh

from addon.core import scene_package as sp
from trainer import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)

# Offset of the back copy of a two-sided emitter, relative to the scene size: large against
# float32 intersection error (~1e-7 relative), small against any visible feature.
EMITTER_OFFSET = 2e-5
# A triangle whose doubled area is below this fraction of its longest edge squared is degenerate.
DEGENERATE = 1e-10
# Local -Z (Blender's emitting direction) onto Mitsuba's local +Z.
FLIP_Z = np.diag([1.0, -1.0, -1.0, 1.0])
_SERIALS = itertools.count()


@dataclasses.dataclass
class LoadedScene:
    mi_scene: object          # mi.Scene
    package: sp.ScenePackage
    resolution: tuple         # (W, H)
    max_depth: int            # Mitsuba max_depth = scene package max_path_length (segments)
    extent: float             # bounding-box diagonal of the geometry (1.0 for an empty scene)
    package_dir: pathlib.Path
    dropped_triangles: dict   # shape name -> degenerate triangles dropped
    # Unique per load in this process: keys recorded kernels (dr.freeze) to this very scene,
    # where id() could be reused by a later scene once this one is freed.
    serial: int = dataclasses.field(default_factory=lambda: next(_SERIALS))


@dataclasses.dataclass
class _Mesh:
    positions: np.ndarray     # world space, float64
    faces: np.ndarray
    normals: object
    uvs: object


def load_scene(package_dir):
    """Load and validate a scene package and build its Mitsuba scene."""
    package_dir = pathlib.Path(package_dir)
    package = sp.load_package(package_dir)
    root = package.root
    dropped, meshes = {}, []
    for shape in package.shapes:
        mesh, n_dropped = _world_mesh(root / shape.mesh, shape)
        dropped[shape.name] = n_dropped
        if len(mesh.faces):
            meshes.append((shape, mesh))
    extent = _extent([m.positions for _, m in meshes])
    scene = {"type": "scene", "sensor": _sensor(package.camera)}
    for i, (shape, mesh) in enumerate(meshes):
        material = package.materials[shape.material]
        for j, obj in enumerate(_shape_objects(shape, mesh, material, root, extent)):
            scene[f"shape{i}_{j}"] = obj
    for i, light in enumerate(package.lights):
        scene[f"light{i}"] = _light(light)
    if package.world is not None:
        scene["world"] = _world(package.world, root)
    return LoadedScene(mi.load_dict(scene), package, tuple(package.camera.resolution),
                       package.max_path_length, extent, package_dir, dropped)


# ---------------------------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------------------------
def _world_mesh(path, shape):
    """Read a PLY, check it, drop degenerate triangles, transform to world space."""
    where = f"{path}: shape {shape.name!r}"
    try:
        tm = trimesh.load(str(path), file_type="ply", process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for a corrupt file
        raise sp.ScenePackageError(f"{where}: unreadable PLY ({exc})") from None
    positions = np.asarray(tm.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(tm.faces, dtype=np.int64).reshape(-1, 3)
    raw = tm.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    fields = raw.dtype.names if raw is not None and raw.dtype.names else ()
    normals = np.stack([raw[c] for c in ("nx", "ny", "nz")], 1) if "nx" in fields else None
    uvs = np.stack([raw["u"], 1.0 - raw["v"]], 1) if "u" in fields else None  # Blender v is up
    for name, a in (("positions", positions), ("normals", normals), ("uvs", uvs)):
        if a is not None and not np.isfinite(a).all():
            raise sp.ScenePackageError(f"{where}: non-finite vertex {name}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(positions)):
        raise sp.ScenePackageError(f"{where}: face indices outside 0..{len(positions) - 1}")
    m = np.asarray(shape.to_world, dtype=np.float64)
    world = positions @ m[:3, :3].T + m[:3, 3]
    keep = _non_degenerate(world, faces)
    if normals is not None:
        normals = normals @ np.linalg.inv(m[:3, :3])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    return _Mesh(world, faces[keep], normals, uvs), int((~keep).sum())


def _non_degenerate(positions, faces):
    tri = positions[faces]
    e0, e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], tri[:, 2] - tri[:, 1]
    area2 = np.linalg.norm(np.cross(e0, e1), axis=1)
    longest = np.max([np.einsum("ij,ij->i", e, e) for e in (e0, e1, e2)], axis=0)
    return area2 > DEGENERATE * longest


def _mi_mesh(name, mesh, bsdf, emitter=None):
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
    return out


def _flipped_behind(mesh, offset):
    """The mesh with reversed winding, moved by ``offset`` against its area-weighted normals."""
    tri = mesh.positions[mesh.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vertex_n = np.zeros_like(mesh.positions)
    for k in range(3):
        np.add.at(vertex_n, mesh.faces[:, k], face_n)
    vertex_n /= np.maximum(np.linalg.norm(vertex_n, axis=1, keepdims=True), 1e-300)
    normals = None if mesh.normals is None else -mesh.normals
    return _Mesh(mesh.positions - offset * vertex_n, mesh.faces[:, ::-1].copy(), normals, mesh.uvs)


def _extent(position_sets):
    if not position_sets:
        return 1.0
    allp = np.concatenate(position_sets)
    diag = float(np.linalg.norm(allp.max(0) - allp.min(0)))
    return diag if diag > 0.0 else 1.0


def _shape_objects(shape, mesh, material, root, extent):
    """The Mitsuba meshes of one package shape (two for a two-sided emitter)."""
    if material.type != "emission":
        return [_mi_mesh(shape.name, mesh, mi.load_dict(_bsdf(material, root)))]
    black = mi.load_dict({"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": 0.0}})
    front = _mi_mesh(shape.name, mesh, black, _area(material.radiance))
    if not material.two_sided:
        return [front]
    back = _flipped_behind(mesh, EMITTER_OFFSET * extent)
    return [front, _mi_mesh(f"{shape.name}.back", back, black, _area(material.radiance))]


# ---------------------------------------------------------------------------------------------
# Materials, lights, camera, world
# ---------------------------------------------------------------------------------------------
def _rgb(value):
    return {"type": "rgb", "value": [float(c) for c in value]}


def _color(value, root):
    if isinstance(value, sp.Texture):
        return {"type": "bitmap", "filename": str(root / value.path),
                "raw": value.colorspace == "linear"}
    return _rgb(value)


def _bsdf(material, root):
    color = _color(material.color, root)
    alpha = material.alpha()
    if material.type == "diffuse":
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": color}}
    if material.type == "conductor":
        lobe = {"type": "conductor", "material": "none", "specular_reflectance": color}
        if alpha > 0.0:
            lobe.update(type="roughconductor", distribution="ggx", alpha=alpha)
        return {"type": "twosided", "bsdf": lobe}
    lobe = {"type": "dielectric", "int_ior": material.ior, "ext_ior": 1.0,
            "specular_reflectance": color, "specular_transmittance": _color(material.color, root)}
    if alpha > 0.0:
        lobe.update(type="roughdielectric", distribution="ggx", alpha=alpha)
    return lobe


def _area(radiance):
    return mi.load_dict({"type": "area", "radiance": _rgb(radiance)})


def _light(light):
    m = np.asarray(light.to_world, dtype=np.float64)
    if light.type == "point":
        return {"type": "point", "position": list(light.position),
                "intensity": _rgb(light.intensity)}
    if light.type == "spot":
        origin, forward, up = m[:3, 3], -m[:3, 2], m[:3, 1]
        return {"type": "spot", "intensity": _rgb(light.intensity),
                "cutoff_angle": light.cutoff_deg, "beam_width": light.beam_width_deg,
                "to_world": mi.ScalarTransform4f().look_at(origin, origin + forward, up)}
    half = np.array(light.size, dtype=np.float64) / 2.0
    sx, sy = (half[0], half[1]) if light.shape == "rectangle" else (half[0], half[0])
    to_world = m @ np.diag([sx, sy, 1.0, 1.0]) @ FLIP_Z
    return {"type": light.shape, "to_world": mi.ScalarTransform4f(to_world.tolist()),
            "bsdf": {"type": "null"}, "emitter": {"type": "area", "radiance": _rgb(light.radiance)}}


def _sensor(cam):
    m = np.asarray(cam.to_world, dtype=np.float64)
    origin, forward, up = m[:3, 3], -m[:3, 2], m[:3, 1]
    width, height = cam.resolution
    return {"type": "perspective", "fov": cam.fov_deg, "fov_axis": cam.fov_axis,
            "near_clip": cam.near, "far_clip": cam.far,
            "to_world": mi.ScalarTransform4f().look_at(origin, origin + forward, up),
            "film": {"type": "hdrfilm", "width": width, "height": height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": 1}}


def _world(world, root):
    if world.type == "constant":
        return {"type": "constant", "radiance": _rgb(world.radiance)}
    return {"type": "envmap", "filename": str(root / world.texture), "scale": world.strength,
            "to_world": mi.ScalarTransform4f(np.asarray(world.to_world).tolist())}
