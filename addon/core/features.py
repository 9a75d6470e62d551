"""Per-pixel features of a pair of renders: the path features of eq. 5 of the paper -- the share of a
pixel's luminance carried by each Heckbert path class (``class.<CLASS>``) or coarse class group
(``group.<NAME>``) -- plus aggregate shares over classes (``agg.*``) and, for the pair (A, B), how
much the two renders disagree (``pair.*``).

Rules, each tested:
- A contribution's luminance (Rec.709) is computed in float64 from its R, G, B channels.  A
  negative luminance is clipped to 0; a NaN or infinite one carries no information and counts as 0.
- Each family is normalised by its own total: class columns by the sum over classes, group columns
  by the sum over groups (the groups partition a Cycles image by material, not by path letter, so the
  two families are never mixed).  A pixel whose family total is 0 has 0 in that family's columns.
- A pixel is *valid* when some family has a total > 0 there (so at least one finite contribution).
  Invalid pixels (all black, or only NaN / Inf contributions) get the blend weight 0.5 downstream.
- When several renders provide the same column (both algorithms output per-class images), the
  features come from the sum of their contributions: twice the samples, so less noisy shares.
- Aggregates (derived from the class shares, so they sum what the individual columns split):
  ``agg.length.<n>`` (classes of path length n), ``agg.specular.<k>`` (k S vertices),
  ``agg.caustic`` (an S vertex before a later D: the light was focused, then scattered),
  ``agg.specular_seen`` (the vertex seen from the eye is S), ``agg.diffuse_only`` (only D
  vertices).  Rare classes that no single column represents well still count in these: columns
  that carry the same kind of transport across scenes transfer better than 1000 sparse classes.
- Disagreement (a deviation from the paper, which uses path features only): called with exactly
  two renders (A, B) that both have R, G, B, ``pair.contrast = (Ya - Yb) / (|Ya| + |Yb|)`` of their
  luminances, in [-1, 1], and ``pair.contrast3x3``, the same of the 3x3 box means (edges repeated).
  Path features cannot tell where A's or B's noise or bias is large in a scene never seen (a room
  lit through a gap looks like any diffuse room); how far the two estimates are apart can.
  ``pair.noise.a`` and ``pair.noise.b``: ``|Y - box3(Y)| / (|Y| + |box3(Y)|)`` of each render, how
  far a pixel stands out of its 3x3 neighbourhood, a noise estimate that one render gives by
  itself (edges and texture count too).  It tells which of the two is noisy where they disagree:
  the same light paths are smooth in a path tracer under a large light (a sky through a window)
  and speckled under a small one behind glass, which path features cannot tell apart.  A
  non-finite luminance counts as 0 here, and 0 / 0 gives 0.  These columns do not make a pixel
  valid: validity stays defined by the path families.
- Only columns carrying energy somewhere become features ("leave out what a scene does not need");
  the model's ``feature_names`` fix the column order, and an absent name is a column of zeros.
"""

import re

import numpy as np

from .paths import CLASS_PREFIX, GROUP_PREFIX, GROUPS, class_id

REC709 = np.array([0.2126, 0.7152, 0.0722])
FAMILIES = (CLASS_PREFIX, GROUP_PREFIX)
AGGREGATE_PREFIX = "agg."
PAIR_PREFIX = "pair."
_CAUSTIC = re.compile("S.*D")
_COMPONENTS = ("R", "G", "B")


def luminance(rgb):
    """Rec.709 luminance of an (..., 3) array, in float64 (1e30 pixels stay finite)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.shape[-1:] != (3,):
        raise ValueError(f"luminance needs an (..., 3) RGB array, got shape {rgb.shape}")
    return rgb @ REC709


def contribution_luminances(channels):
    """Luminance of every ``class.*`` / ``group.*`` contribution in a channel dict, keyed by column
    name (``"class.LDSE"``); a column with only some of R, G, B is an error naming it."""
    columns = {}
    for column in sorted({name.rsplit(".", 1)[0] for name in channels if name.startswith(FAMILIES)}):
        _check_column(column)
        missing = [c for c in _COMPONENTS if f"{column}.{c}" not in channels]
        if missing:
            raise ValueError(f"contribution {column!r} lacks channel(s) {', '.join(missing)}")
        columns[column] = luminance(np.stack([channels[f"{column}.{c}"] for c in _COMPONENTS], axis=-1))
    return columns


def _check_column(column):
    family, _, name = column.partition(".")
    if family + "." == CLASS_PREFIX:
        class_id(name)
    elif name not in GROUPS:
        raise ValueError(f"unknown class group in channel {column!r}; known: {', '.join(GROUPS)}")


def _clean(values):
    """Clip negatives to 0 and drop NaN / Inf: such a contribution tells nothing about the pixel."""
    return np.where(np.isfinite(values), np.maximum(values, 0.0), 0.0)


def path_features(*renders):
    """Features of one pixel grid from the channel dicts of one or more renders of it.

    Returns ``(columns, valid)``: ``columns`` maps every column name found to a float32 share per
    pixel (same shape as the channels), ``valid`` is the boolean mask of pixels with information.
    """
    summed = {}
    for channels in renders:
        for column, lum in contribution_luminances(channels).items():
            summed[column] = summed.get(column, 0.0) + _clean(lum)
    if not summed:
        raise ValueError("no class.* or group.* contribution channels in any render")
    shape = next(iter(summed.values())).shape
    columns, valid = {}, np.zeros(shape, dtype=bool)
    for family in FAMILIES:
        names = [name for name in summed if name.startswith(family)]
        if not names:
            continue
        total = sum(summed[name] for name in names)
        has_energy = total > 0
        valid |= has_energy
        safe_total = np.where(has_energy, total, 1.0)
        for name in names:
            columns[name] = np.where(has_energy, summed[name] / safe_total, 0.0).astype(np.float32)
    columns.update(aggregate_columns(columns))
    if len(renders) == 2 and all(c in r for r in renders for c in _COMPONENTS):
        columns.update(pair_columns(*(np.stack([r[c] for c in _COMPONENTS], axis=-1) for r in renders)))
    return columns, valid


def aggregate_keys(name):
    """The ``agg.*`` columns a class (``"LDSE"``) counts in, see the module docstring."""
    vertices = name[1:-1]
    keys = [f"{AGGREGATE_PREFIX}length.{len(vertices) + 1}", f"{AGGREGATE_PREFIX}specular.{vertices.count('S')}"]
    if _CAUSTIC.search(vertices):
        keys.append(f"{AGGREGATE_PREFIX}caustic")
    if vertices.endswith("S"):
        keys.append(f"{AGGREGATE_PREFIX}specular_seen")
    if vertices and "S" not in vertices:
        keys.append(f"{AGGREGATE_PREFIX}diffuse_only")
    return keys


def aggregate_columns(columns):
    """Sums of the ``class.*`` share columns by ``aggregate_keys``, float32."""
    sums = {}
    for column, share in columns.items():
        if column.startswith(CLASS_PREFIX):
            for key in aggregate_keys(column[len(CLASS_PREFIX):]):
                sums[key] = sums.get(key, 0.0) + share.astype(np.float64)
    return {key: total.astype(np.float32) for key, total in sums.items()}


def pair_columns(rgb_a, rgb_b):
    """``pair.contrast``, ``pair.contrast3x3``, ``pair.noise.a`` and ``pair.noise.b`` of two
    (H, W, 3) renders, float32 (H, W)."""
    ya, yb = (_finite_or_zero(luminance(x)) for x in (rgb_a, rgb_b))
    if ya.shape != yb.shape or ya.ndim != 2:
        raise ValueError(f"pair features need two renders of the same (H, W) size, got {ya.shape} and {yb.shape}")
    box_a, box_b = _box3(ya), _box3(yb)
    return {f"{PAIR_PREFIX}contrast": _contrast(ya, yb),
            f"{PAIR_PREFIX}contrast3x3": _contrast(box_a, box_b),
            f"{PAIR_PREFIX}noise.a": np.abs(_contrast(ya, box_a)),
            f"{PAIR_PREFIX}noise.b": np.abs(_contrast(yb, box_b))}


def _finite_or_zero(values):
    return np.where(np.isfinite(values), values, 0.0)


def _contrast(x, y):
    scale = np.abs(x) + np.abs(y)
    return np.divide(x - y, scale, out=np.zeros_like(scale), where=scale > 0).astype(np.float32)


def _box3(image):
    """3x3 box mean with the edge pixels repeated; float64 keeps 1e30 finite."""
    padded = np.pad(image, 1, mode="edge")
    h, w = image.shape
    return sum(padded[i:i + h, j:j + w] for i in range(3) for j in range(3)) / 9.0


def used_columns(columns):
    """Names of the columns that are non-zero somewhere, in a stable (sorted) order."""
    return sorted(name for name, values in columns.items() if np.any(values != 0))


def feature_matrix(columns_by_name, names):
    """Dense float32 (n_pixels, len(names)) matrix in the model's column order; absent names are 0.

    Columns not in ``names`` are left out: a model cannot use a path class it was not trained on.
    """
    if not columns_by_name:
        raise ValueError("feature_matrix needs at least one column to know the pixel count")
    n = next(iter(columns_by_name.values())).size
    matrix = np.zeros((n, len(names)), dtype=np.float32)
    for j, name in enumerate(names):
        if name in columns_by_name:
            values = np.asarray(columns_by_name[name]).reshape(-1)
            if values.size != n:
                raise ValueError(f"feature column {name!r} has {values.size} pixels, expected {n}")
            matrix[:, j] = values
    return matrix


def feature_bytes(width, height, n_columns):
    """Bytes of a dense float32 feature matrix (the paper's 512 classes at 1280x720: 1.9 GB)."""
    return int(width) * int(height) * int(n_columns) * np.dtype(np.float32).itemsize
