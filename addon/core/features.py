"""Per-pixel path features (eq. 5 of the paper): the share of a pixel's luminance carried by each
Heckbert path class (``class.<CLASS>``) or coarse class group (``group.<NAME>``).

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
- Only columns carrying energy somewhere become features ("leave out what a scene does not need");
  the model's ``feature_names`` fix the column order, and an absent name is a column of zeros.
"""

import numpy as np

from .paths import CLASS_PREFIX, GROUP_PREFIX, GROUPS, class_id

REC709 = np.array([0.2126, 0.7152, 0.0722])
FAMILIES = (CLASS_PREFIX, GROUP_PREFIX)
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
    return columns, valid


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
