"""Faces of two objects that lie in one plane, face the same way and overlap (z-fighting).

A scene defect that renderers resolve differently: which of the two faces a ray hits depends on
each renderer's rounding, and a ray leaving one can be caught by the other at distance ~0.  In
``water_pool`` the wall behind the pool overlapped the pool's own back wall; seen through the water,
Cycles rendered the overlap black and Mitsuba lit it (0.56x there, docs/conventions.md).  The
exporter warns, naming the objects; it does not refuse, since such faces may be where nothing sees
them.  Faces back to back (a box standing on the floor) are not reported: they are everywhere in
artists' scenes and were harmless in every scene measured but one (docs/conventions.md).

numpy only: the exporter calls it inside Blender.
"""

import numpy as np

from .scene_package import mesh_path

NORMAL_STEP = 1e-3      # normals within about this much (radians) count as one orientation
PLANE_STEP = 1e-5       # plane offsets within this fraction of the scene diagonal count as one plane
MIN_AREA = 1e-6         # overlaps below this fraction of the diagonal squared are rounding (shared edges)
MAX_EXACT = 2000        # triangle pairs clipped exactly per pair of objects; the rest are extrapolated


def world_triangles(positions, faces, to_world):
    """(M, 3, 3) float64 world-space corners of a mesh's triangles under a 4x4 ``to_world``."""
    matrix = np.asarray(to_world, dtype=np.float64).reshape(4, 4)
    points = np.asarray(positions, dtype=np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    return points[np.asarray(faces, dtype=np.int64)]


def coplanar_overlaps(parts):
    """``[(name_a, name_b, area)]``, largest first: pairs of ``parts`` (``(name, triangles)`` with
    triangles as from ``world_triangles``) whose faces overlap in one plane facing the same way.
    Faces of one part are not compared with each other.  Degenerate and non-finite triangles are
    left out."""
    names = [name for name, _ in parts]
    chunks = [np.asarray(t, dtype=np.float64).reshape(-1, 3, 3) for _, t in parts]
    if len(chunks) < 2:
        return []
    triangles = np.concatenate(chunks)
    owner = np.repeat(np.arange(len(chunks)), [len(c) for c in chunks])
    finite = np.isfinite(triangles.reshape(len(triangles), 9).sum(axis=1))
    triangles, owner = triangles[finite], owner[finite]
    if len(triangles) == 0:
        return []
    diagonal = float(np.linalg.norm(triangles.reshape(-1, 3).max(0) - triangles.reshape(-1, 3).min(0)))
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    length = np.linalg.norm(cross, axis=1)
    longest = np.max([np.sum((triangles[:, k] - triangles[:, k - 1]) ** 2, axis=1) for k in range(3)], axis=0)
    keep = length > 1e-9 * longest   # slivers and repeated corners have no plane
    triangles, owner, normal = triangles[keep], owner[keep], cross[keep] / length[keep, None]
    if len(triangles) < 2:
        return []
    offset = np.einsum("ij,ij->i", normal, triangles[:, 0])
    keys = np.column_stack([np.round(normal / NORMAL_STEP), np.round(offset / (PLANE_STEP * diagonal))]).astype(np.int64)
    # Only planes holding two triangles or more matter: a hash of the key (equal keys, equal hashes)
    # finds them in one 1D sort, and the exact sort runs on those alone.
    hashed = keys @ np.array([0x9E3779B97F4A7C15 - (1 << 64), 0xC2B2AE3D27D4EB4F - (1 << 64),
                              0x165667B19E3779F9, 0x27D4EB2F165667C5], dtype=np.int64)
    _, where, counts = np.unique(hashed, return_inverse=True, return_counts=True)
    shared = np.flatnonzero(counts[where.ravel()] > 1)
    order = shared[np.lexsort(keys[shared].T)]
    if len(order) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, (np.diff(keys[order], axis=0) != 0).any(axis=1)])
    owners = owner[order]
    mixed = np.minimum.reduceat(owners, starts) != np.maximum.reduceat(owners, starts)
    ends = np.r_[starts[1:], len(order)]
    areas = {}
    for lo, hi in zip(starts[mixed], ends[mixed]):
        members = order[lo:hi]
        _overlaps_in_plane(triangles[members], owner[members], normal[members[0]], areas)
    found = [(names[a], names[b], area) for (a, b), area in areas.items() if area > MIN_AREA * diagonal ** 2]
    return sorted(found, key=lambda item: -item[2])


def _overlaps_in_plane(triangles, owner, normal, areas):
    """Add the overlap area of every pair of different owners' triangles of one plane to ``areas``."""
    drop = int(np.argmax(np.abs(normal)))
    flat = np.delete(triangles, drop, axis=2)        # (n, 3, 2): the plane seen along its main axis
    if np.cross(flat[0, 1] - flat[0, 0], flat[0, 2] - flat[0, 0]) < 0:
        flat = flat[:, ::-1]                         # counter-clockwise (one orientation per group)
    scale = 1.0 / abs(normal[drop])                  # projected area -> area in the plane
    low, high = flat.min(axis=1), flat.max(axis=1)
    # Each owner against the owners with more triangles only (a rug on a million-triangle floor
    # costs rug x floor, never floor x floor), by a sweep along x: the candidates of a triangle
    # start at most one triangle width before it in x.
    present, sizes = np.unique(owner, return_counts=True)
    rank = np.empty(owner.max() + 1, np.int64)
    rank[present[np.argsort(sizes, kind="stable")]] = np.arange(len(present))
    for o in present:
        a, b = _box_pairs(np.flatnonzero(owner == o), np.flatnonzero(rank[owner] > rank[o]), low, high)
        pair_key = owner[b] * (owner.max() + 1) + o
        for key in np.unique(pair_key):
            chosen = np.flatnonzero(pair_key == key)
            # Exact areas of at most MAX_EXACT pairs, spread over them, stand for all of them: a
            # warning needs the size of the overlap, not its last digit.
            sample = chosen[np.linspace(0, len(chosen) - 1, min(len(chosen), MAX_EXACT)).astype(np.int64)]
            area = sum(_intersection_area(flat[i], flat[j]) for i, j in zip(a[sample], b[sample]))
            if area > 0:
                name = tuple(sorted((int(o), int(owner[b[chosen[0]]]))))
                areas[name] = areas.get(name, 0.0) + area * scale * len(chosen) / len(sample)


def _cells(index, low, high, size):
    """(triangle, cell key) for every grid cell of side ``size`` that a triangle's box touches."""
    first = np.floor(low[index] / size).astype(np.int64)
    span = np.floor(high[index] / size).astype(np.int64) - first + 1
    count = span[:, 0] * span[:, 1]
    row = np.repeat(np.arange(len(index)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    cx, cy = first[row, 0] + k % span[row, 0], first[row, 1] + k // span[row, 0]
    return index[row], cx * (1 << 32) + cy


def _box_pairs(mine, theirs, low, high):
    """Arrays (a in ``mine``, b in ``theirs``) of the pairs whose 2D boxes overlap, found through a
    uniform grid with cells the size of a typical triangle of ``theirs``."""
    if len(mine) == 0 or len(theirs) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    extent = (high[theirs] - low[theirs]).max(axis=1)
    size = max(float(np.median(extent)), 1e-12 * float(np.abs(high).max() + 1))
    # A triangle far larger than the cells (a floor of two triangles) would touch too many cells.
    large = extent > 64 * size
    their_cells = _cells(theirs[~large], low, high, size)
    mine_extent = (high[mine] - low[mine]).max(axis=1)
    my_cells = _cells(mine[mine_extent <= 64 * size], low, high, size)
    order = np.argsort(their_cells[1], kind="stable")
    tri, key = their_cells[0][order], their_cells[1][order]
    first = np.searchsorted(key, my_cells[1], "left")
    count = np.searchsorted(key, my_cells[1], "right") - first
    row = np.repeat(np.arange(len(first)), count)
    b = tri[first[row] + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)]
    a = my_cells[0][row]
    # The rest: big triangles of either side against everything of the other side.
    big_mine, big_theirs = mine[mine_extent > 64 * size], theirs[large]
    a = np.concatenate([a, np.repeat(big_mine, len(theirs)), np.repeat(mine, len(big_theirs))])
    b = np.concatenate([b, np.tile(theirs, len(big_mine)), np.tile(big_theirs, len(mine))])
    n = np.int64(len(low))
    pairs = np.unique(a.astype(np.int64) * n + b)     # a pair seen in several cells, once
    a, b = pairs // n, pairs % n
    keep = (low[a] < high[b]).all(axis=1) & (low[b] < high[a]).all(axis=1)
    return a[keep], b[keep]


def _intersection_area(subject, clip):
    """Area of the intersection of two counter-clockwise 2D triangles (Sutherland-Hodgman)."""
    polygon = [tuple(p) for p in subject]
    for k in range(3):
        (ax, ay), (bx, by) = clip[k], clip[(k + 1) % 3]
        inside = [(bx - ax) * (py - ay) - (by - ay) * (px - ax) for px, py in polygon]
        clipped = []
        for m, point in enumerate(polygon):
            n = (m + 1) % len(polygon)
            if inside[m] >= 0:
                clipped.append(point)
            if (inside[m] >= 0) != (inside[n] >= 0):
                t = inside[m] / (inside[m] - inside[n])
                clipped.append((point[0] + t * (polygon[n][0] - point[0]), point[1] + t * (polygon[n][1] - point[1])))
        polygon = clipped
        if len(polygon) < 3:
            return 0.0
    x, y = np.array(polygon).T
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def package_warnings(package, meshes):
    """One warning line per pair of a scene package's shapes whose faces fight in one plane;
    ``meshes`` maps mesh names to the ``MeshData`` the package's shapes refer to by path."""
    by_path = {mesh_path(name): data for name, data in meshes.items()}
    parts = [(shape.name, world_triangles(by_path[shape.mesh].positions, by_path[shape.mesh].faces, shape.to_world))
             for shape in package.shapes]
    return [f"objects {a!r} and {b!r} have faces in one plane, facing the same way, that overlap "
            f"({area:.3g} square units): renderers resolve such faces differently (z-fighting), so "
            f"Cycles and Mitsuba may disagree there; move one of them off the plane"
            for a, b, area in coplanar_overlaps(parts)]
