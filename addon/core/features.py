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
- *Reduced renders* (a production frame's, ``render_columns``): a renderer told which columns a
  model reads keeps one luminance channel (``<column>.Y``) per class the model reads, folds every
  other class into ``class.rest.Y`` and accumulates the model's ``agg.*.Y`` over all classes
  itself, so its memory follows the model, not the hundreds of classes of a 720p frame.  The
  family total (kept classes + rest) and every share are those of the full render; an aggregate
  is its own sum over classes instead of a sum of float32 shares (a rounding apart).  Renders that
  give class columns must be all full or all reduced alike.
- Memory: features are computed block by block of image rows (``CHUNK_PIXELS``), and only the
  columns asked for (``model_features``, ``feature_blocks``): every contribution still adds to its
  family's total, but only the shares a model reads are kept.  The 3x3 box reads one halo row on
  each side of a block, so a block's values are the whole image's, bit for bit.  At 1920x1080 the
  bundled model's features streamed into the forest peak at ~21 MB beyond the inputs
  (docs/inference.md); the old whole-image dict of every column peaked at 1.85 GB.
"""

import re

import numpy as np

from .paths import CLASS_PREFIX, GROUP_PREFIX, GROUPS, class_id

REC709 = np.array([0.2126, 0.7152, 0.0722])
FAMILIES = (CLASS_PREFIX, GROUP_PREFIX)
AGGREGATE_PREFIX = "agg."
REST_COLUMN = f"{CLASS_PREFIX}rest"
LUMINANCE = "Y"
PAIR_PREFIX = "pair."
PAIR_COLUMNS = [f"{PAIR_PREFIX}{name}" for name in ("contrast", "contrast3x3", "noise.a", "noise.b")]
# Pixels per block of rows: a block's float64 luminances stay in the CPU cache, and memory is set by
# this, not by the image size (1920x1080 has 2 M pixels).
CHUNK_PIXELS = 1 << 14
_CAUSTIC = re.compile("S.*D")
_COMPONENTS = ("R", "G", "B")


def luminance(rgb):
    """Rec.709 luminance of an (..., 3) array, in float64 (1e30 pixels stay finite)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.shape[-1:] != (3,):
        raise ValueError(f"luminance needs an (..., 3) RGB array, got shape {rgb.shape}")
    return rgb @ REC709


def _check_column(column):
    family, _, name = column.partition(".")
    if column == REST_COLUMN:
        return
    if family + "." == CLASS_PREFIX:
        class_id(name)
    elif name not in GROUPS:
        raise ValueError(f"unknown class group in channel {column!r}; known: {', '.join(GROUPS)}")


def _clean(values):
    """Clip negatives to 0 and drop NaN / Inf: such a contribution tells nothing about the pixel."""
    return np.where(np.isfinite(values), np.maximum(values, 0.0), 0.0)


class _Plan:
    """What the features of some renders need, checked once before any pixel is touched.

    ``families`` maps each family prefix to its contribution columns in the order ``path_features``
    sums them (renders in order, each render's columns sorted; a column first seen in a later render
    comes after), each with the channel dicts that provide it; ``aggregates`` maps every ``agg.*``
    name to its member class columns in that order; ``pair`` holds the two RGB triples of (A, B)
    when both have R, G, B; ``shape`` is the (H, W) every channel shares.
    """

    def __init__(self, renders):
        providers, given = {}, {}
        for channels in renders:
            columns = {n.rsplit(".", 1)[0] for n in channels if n.startswith(FAMILIES + (AGGREGATE_PREFIX,))}
            for column in sorted(columns):
                if column.startswith(AGGREGATE_PREFIX):
                    aggregate_keys_check(column)
                else:
                    _check_column(column)
                if f"{column}.{LUMINANCE}" not in channels:
                    missing = [c for c in _COMPONENTS if f"{column}.{c}" not in channels]
                    if missing:
                        raise ValueError(f"contribution {column!r} lacks channel(s) {', '.join(missing)} "
                                         f"(or one {column}.{LUMINANCE})")
                (given if column.startswith(AGGREGATE_PREFIX) else providers).setdefault(column, []).append(channels)
        if not providers:
            raise ValueError("no class.* or group.* contribution channels in any render")
        self.providers = providers
        self.families = {family: [c for c in providers if c.startswith(family)] for family in FAMILIES}
        self.given = given
        self.aggregates = {} if self._reduced(renders) else self._member_aggregates()
        self.pair = None
        if len(renders) == 2 and all(c in r for r in renders for c in _COMPONENTS):
            self.pair = tuple(tuple(r[c] for c in _COMPONENTS) for r in renders)
        self.shape = self._common_shape(renders)

    def _reduced(self, renders):
        """True for reduced renders (their ``agg.*`` come with them); mixed ones are an error."""
        layouts = {tuple(sorted(n for n in channels if n.startswith((CLASS_PREFIX, AGGREGATE_PREFIX))))
                   for channels in renders if any(n.startswith(CLASS_PREFIX) for n in channels)}
        reduced = [any(n.startswith(REST_COLUMN + ".") for n in layout) for layout in layouts]
        if any(reduced) and len(layouts) > 1:
            raise ValueError("renders with class channels must be all full or all reduced with the same "
                             f"columns ({REST_COLUMN}); got {len(layouts)} different layouts")
        if self.given and not any(reduced):
            raise ValueError(f"agg.* channels ({', '.join(sorted(self.given))}) come only with a reduced "
                             f"render, which has {REST_COLUMN}")
        return any(reduced)

    def _member_aggregates(self):
        aggregates = {}
        for column in self.families[CLASS_PREFIX]:
            for key in aggregate_keys(column[len(CLASS_PREFIX):]):
                aggregates.setdefault(key, []).append(column)
        return aggregates

    def _common_shape(self, renders):
        arrays = [(name, channels[name]) for column, sources in (*self.providers.items(), *self.given.items())
                  for channels in sources for name in _column_channels(channels, column)]
        if self.pair:
            arrays += [(c, channels[c]) for channels in renders for c in _COMPONENTS]
        shape = np.shape(arrays[0][1])
        for name, values in arrays:
            if np.ndim(values) != 2 or np.shape(values) != shape:
                raise ValueError(f"channel {name!r} has shape {np.shape(values)}; every contribution and "
                                 f"R, G, B channel must be one (H, W) image of shape {shape}")
        return shape

    def names(self):
        """Every column these renders give, in ``path_features``' order."""
        names = [column for family in FAMILIES for column in self.families[family] if column != REST_COLUMN]
        names += list(self.aggregates) + list(self.given)
        if self.pair:
            names += PAIR_COLUMNS
        return names

    def block(self, names, rows):
        """Float32 ``(pixels of rows, len(names))`` features and the valid mask of image ``rows``."""
        wanted = set(names)
        needed = wanted | {c for key in wanted & set(self.aggregates) for c in self.aggregates[key]}
        shares, valid = {}, np.zeros((rows.stop - rows.start, self.shape[1]), bool)
        for family in FAMILIES:
            if not self.families[family]:
                continue
            total, kept = 0, {}
            for column in self.families[family]:
                summed = self._luminance(self.providers[column], column, rows)
                total = total + summed
                if column in needed:
                    kept[column] = summed
            if family == CLASS_PREFIX:
                kept.update((key, self._luminance(self.given[key], key, rows)) for key in wanted & set(self.given))
            has_energy = total > 0
            valid |= has_energy
            safe_total = np.where(has_energy, total, 1.0)
            for column, summed in kept.items():
                shares[column] = np.where(has_energy, summed / safe_total, 0.0).astype(np.float32)
        for key in wanted & set(self.aggregates):
            # float64 sums of the float32 shares, in class order: the values the models were trained on.
            shares[key] = sum(shares[c].astype(np.float64) for c in self.aggregates[key]).astype(np.float32)
        if self.pair and wanted & set(PAIR_COLUMNS):
            shares.update(_pair_rows(*self.pair, rows))
        X = np.zeros((valid.size, len(names)), np.float32)
        for j, name in enumerate(names):
            if name in shares:
                X[:, j] = shares[name].reshape(-1)
        return X, valid.reshape(-1)

    @staticmethod
    def _luminance(sources, column, rows):
        """Float64 luminance of ``column`` in image ``rows``, summed over the renders giving it."""
        summed = 0.0
        for channels in sources:
            if f"{column}.{LUMINANCE}" in channels:
                values = np.asarray(channels[f"{column}.{LUMINANCE}"])[rows].astype(np.float64)
            else:
                values = _rows_luminance([channels[f"{column}.{c}"] for c in _COMPONENTS], rows)
            summed = summed + _clean(values)
        return summed

    def row_blocks(self, chunk_pixels):
        """Slices of image rows holding about ``chunk_pixels`` pixels each (at least one row)."""
        height, width = self.shape
        step = max(1, int(chunk_pixels) // max(width, 1))
        return [slice(start, min(height, start + step)) for start in range(0, height, step)]


def _column_channels(channels, column):
    luminance_channel = f"{column}.{LUMINANCE}"
    return [luminance_channel] if luminance_channel in channels else [f"{column}.{c}" for c in _COMPONENTS]


def _rows_luminance(rgb, rows, halo=0):
    """Luminance of image ``rows`` of an (R, G, B) triple of (H, W) arrays; ``halo`` more rows on
    each side, an edge row repeated past the image's border (for the 3x3 box)."""
    height = np.shape(rgb[0])[0]
    index = np.clip(np.arange(rows.start - halo, rows.stop + halo), 0, height - 1)
    return luminance(np.stack([np.asarray(channel)[index] for channel in rgb], axis=-1))


def feature_blocks(renders, names, chunk_pixels=CHUNK_PIXELS):
    """Yield ``(rows, X, valid)`` for successive slices of image rows: the float32 features
    ``(pixels, len(names))`` in ``names``' order and the flat valid mask of those rows.

    Only the columns in ``names`` are computed (an ``agg.*`` column also needs its member shares;
    every contribution's luminance still counts in the family totals), so memory per block is set by
    ``chunk_pixels``, not by the image size or the number of classes.  Values equal
    ``path_features``' bit for bit; a name the renders do not give is a column of zeros.
    """
    plan = _Plan(renders)
    names = list(names)
    for rows in plan.row_blocks(chunk_pixels):
        X, valid = plan.block(names, rows)
        yield rows, X, valid


def model_features(renders, names, chunk_pixels=CHUNK_PIXELS):
    """``(X, valid)``: the float32 ``(H*W, len(names))`` feature matrix of ``names``, built block by
    block as ``feature_blocks`` computes it, and the (H, W) valid mask."""
    return _fill(_Plan(renders), list(names), np.zeros, chunk_pixels)


def _fill(plan, names, allocate, chunk_pixels=CHUNK_PIXELS):
    height, width = plan.shape
    X = allocate((height * width, len(names)), np.float32)
    valid = np.zeros(height * width, bool)
    for rows in plan.row_blocks(chunk_pixels):
        pixels = slice(rows.start * width, rows.stop * width)
        X[pixels], valid[pixels] = plan.block(names, rows)
    return X, valid.reshape(plan.shape)


def feature_columns(*renders):
    """Names of every column ``path_features`` gives for these renders, without computing them."""
    return _Plan(renders).names()


def path_features(*renders):
    """Features of one pixel grid from the channel dicts of one or more renders of it.

    Returns ``(columns, valid)``: ``columns`` maps every column name found to a float32 share per
    pixel ((H, W), like the channels), ``valid`` is the boolean mask of pixels with information.
    Computed block by block like ``model_features`` (one implementation); to read only a model's
    columns, call that instead.
    """
    plan = _Plan(renders)
    names = plan.names()
    # Column-major, so that each column handed out is one contiguous (H, W) image.
    matrix, valid = _fill(plan, names, lambda shape, dtype: np.zeros(shape, dtype, order="F"))
    return {name: matrix[:, j].reshape(plan.shape) for j, name in enumerate(names)}, valid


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


def aggregate_keys_check(key):
    """Raise unless ``key`` is an ``agg.*`` column some class counts in."""
    fixed = {f"{AGGREGATE_PREFIX}{k}" for k in ("caustic", "specular_seen", "diffuse_only")}
    if key in fixed or re.fullmatch(rf"{re.escape(AGGREGATE_PREFIX)}(length\.[1-9]\d*|specular\.\d+)", key):
        return
    raise ValueError(f"unknown aggregate column {key!r}")


def render_columns(names):
    """What a reduced render must give for the features ``names``: (class columns kept, ``agg.*``
    columns), both sorted; every other class goes to ``REST_COLUMN``."""
    classes = sorted({n for n in names if n.startswith(CLASS_PREFIX) and n != REST_COLUMN})
    aggregates = sorted({n for n in names if n.startswith(AGGREGATE_PREFIX)})
    for column in classes:
        _check_column(column)
    for key in aggregates:
        aggregate_keys_check(key)
    return classes, aggregates


def column_targets(name, classes, aggregates):
    """The reduced columns a contribution of class ``name`` (``"LDSE"``) adds its luminance to."""
    own = CLASS_PREFIX + name
    return [own if own in classes else REST_COLUMN] + [k for k in aggregate_keys(name) if k in aggregates]


def pair_columns(rgb_a, rgb_b):
    """``pair.contrast``, ``pair.contrast3x3``, ``pair.noise.a`` and ``pair.noise.b`` of two
    (H, W, 3) renders, float32 (H, W)."""
    rgb_a, rgb_b = np.asarray(rgb_a), np.asarray(rgb_b)
    if rgb_a.shape != rgb_b.shape or rgb_a.ndim != 3 or rgb_a.shape[-1] != 3:
        raise ValueError(f"pair features need two renders of the same (H, W, 3) size, got {rgb_a.shape} "
                         f"and {rgb_b.shape}")
    return _pair_rows(np.moveaxis(rgb_a, -1, 0), np.moveaxis(rgb_b, -1, 0), slice(0, rgb_a.shape[0]))


def _pair_rows(rgb_a, rgb_b, rows):
    """The ``pair.*`` columns of image ``rows`` from (R, G, B) triples; one halo row on each side
    gives the 3x3 box means at a block's border the values of the whole image."""
    ya, yb = (_finite_or_zero(_rows_luminance(rgb, rows, halo=1)) for rgb in (rgb_a, rgb_b))
    box_a, box_b = _box3(ya), _box3(yb)
    ya, yb = ya[1:-1], yb[1:-1]
    return {f"{PAIR_PREFIX}contrast": _contrast(ya, yb),
            f"{PAIR_PREFIX}contrast3x3": _contrast(box_a, box_b),
            f"{PAIR_PREFIX}noise.a": np.abs(_contrast(ya, box_a)),
            f"{PAIR_PREFIX}noise.b": np.abs(_contrast(yb, box_b))}


def _finite_or_zero(values):
    return np.where(np.isfinite(values), values, 0.0)


def _contrast(x, y):
    scale = np.abs(x) + np.abs(y)
    return np.divide(x - y, scale, out=np.zeros_like(scale), where=scale > 0).astype(np.float32)


def _box3(rows):
    """3x3 box mean of the inner rows of ``rows`` (one extra row above and below), edge columns
    repeated; float64 keeps 1e30 finite."""
    padded = np.pad(rows, ((0, 0), (1, 1)), mode="edge")
    h, w = rows.shape[0] - 2, rows.shape[1]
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
