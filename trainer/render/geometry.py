"""Scene geometry in numpy, shared by the Mitsuba and LuxCore loaders: meshes read from a package
and placed in world space, degenerate triangles dropped, the unit-size transform, and the flipped
back copy of a two-sided emitter.  Neither renderer is imported here.
"""

import dataclasses

import numpy as np
import trimesh

from addon.core import scene_package as sp

# Offset of the back copy of a two-sided emitter, relative to the scene size: large against
# float32 intersection error (~1e-7 relative), small against any visible feature.
EMITTER_OFFSET = 2e-5
# A triangle whose doubled area is below this fraction of its longest edge squared is degenerate.
DEGENERATE = 1e-10


@dataclasses.dataclass
class Mesh:
    positions: np.ndarray     # world space, float64
    faces: np.ndarray
    normals: object
    uvs: object
    # (N, 4) or None: world-space unit tangents (xyz) and bitangent signs (w) of a normal map's UV map
    tangents: object = None


@dataclasses.dataclass
class UnitSize:
    """The similarity p -> (p - center) * scale that gives the geometry a unit diagonal."""

    center: np.ndarray
    scale: float
    extent: float  # the geometry's diagonal after the transform

    @classmethod
    def of(cls, position_sets):
        if not position_sets:
            return cls(np.zeros(3), 1.0, 1.0)
        allp = np.concatenate(position_sets)
        lo, hi = allp.min(0), allp.max(0)
        diag = float(np.linalg.norm(hi - lo))
        if not diag > 0.0:  # a single point: move it to the origin, keep the units
            return cls(lo, 1.0, 1.0)
        return cls((lo + hi) / 2.0, 1.0 / diag, 1.0)

    def points(self, p):
        return (np.asarray(p, dtype=np.float64) - self.center) * self.scale

    def matrix(self, to_world):
        """A package to_world (4x4) followed by this transform."""
        m = np.diag([self.scale, self.scale, self.scale, 1.0])
        m[:3, 3] = -self.center * self.scale
        return m @ np.asarray(to_world, dtype=np.float64)

    def intensity(self, rgb):
        """Point / spot intensity (W/sr) that keeps the irradiance I / d^2 at scaled distances."""
        return tuple(float(c) * self.scale ** 2 for c in rgb)


def world_mesh(path, shape):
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
    tangents = np.stack([raw[c] for c in ("tx", "ty", "tz", "ts")], 1).astype(np.float64) if "tx" in fields else None
    for name, a in (("positions", positions), ("normals", normals), ("uvs", uvs), ("tangents", tangents)):
        if a is not None and not np.isfinite(a).all():
            raise sp.ScenePackageError(f"{where}: non-finite vertex {name}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(positions)):
        raise sp.ScenePackageError(f"{where}: face indices outside 0..{len(positions) - 1}")
    m = np.asarray(shape.to_world, dtype=np.float64)
    world = positions @ m[:3, :3].T + m[:3, 3]
    keep = non_degenerate(world, faces)
    if normals is not None:
        normals = normals @ np.linalg.inv(m[:3, :3])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    if tangents is not None:
        # A direction: the exporter allows normal maps on rotated, uniformly scaled objects only,
        # where the object-space frame of Cycles and this world-space one are the same rotated.
        tangents[:, :3] = tangents[:, :3] @ m[:3, :3].T
        tangents[:, :3] /= np.maximum(np.linalg.norm(tangents[:, :3], axis=1, keepdims=True), 1e-30)
    return Mesh(world, faces[keep], normals, uvs, tangents), int((~keep).sum())


def non_degenerate(positions, faces):
    tri = positions[faces]
    e0, e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], tri[:, 2] - tri[:, 1]
    area2 = np.linalg.norm(np.cross(e0, e1), axis=1)
    longest = np.max([np.einsum("ij,ij->i", e, e) for e in (e0, e1, e2)], axis=0)
    return area2 > DEGENERATE * longest


def flipped_behind(mesh, offset):
    """The mesh with reversed winding, moved by ``offset`` against its area-weighted normals."""
    tri = mesh.positions[mesh.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vertex_n = np.zeros_like(mesh.positions)
    for k in range(3):
        np.add.at(vertex_n, mesh.faces[:, k], face_n)
    vertex_n /= np.maximum(np.linalg.norm(vertex_n, axis=1, keepdims=True), 1e-300)
    normals = None if mesh.normals is None else -mesh.normals
    return Mesh(mesh.positions - offset * vertex_n, mesh.faces[:, ::-1].copy(), normals, mesh.uvs, mesh.tangents)
