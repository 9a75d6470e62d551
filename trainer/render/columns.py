"""Where a class-tagging renderer puts a contribution: one RGB image per class, or a reduced set.

A training capture keeps every class (``FullClassSums``: class id -> (pixels, RGB) sums), because the
training set chooses its features later.  A production frame renders for one model, which reads a few
dozen columns of the hundreds of classes a 720p frame holds (844 in one measured scene, 19.4 GB of
class sums).  ``ReducedClassSums`` keeps one float32 luminance image per column of
``addon.core.features.render_columns``: each class the model reads, ``class.rest`` for every other
class, and each ``agg.*`` the model reads, summed over all classes (``column_targets``).  Features
computed from it are the full render's (``addon/core/features.py``, "Reduced renders").
"""

import numpy as np

from addon.core import paths
from addon.core.features import LUMINANCE, REC709, REST_COLUMN, column_targets, render_columns

UNMAPPED = 0xFFFFFFFF


class ReducedColumns:
    """The columns of a reduced render and, per class id, the columns its contributions add to."""

    def __init__(self, names, max_length):
        self.classes, self.aggregates = render_columns(names)
        self.columns = self.classes + [REST_COLUMN] + self.aggregates
        self.n_classes = paths.class_count(max_length)
        self._index = {column: slot for slot, column in enumerate(self.columns)}
        self._targets = {}

    def targets(self, cid):
        """Slots (indices into ``columns``) that class ``cid`` adds to; the first is its own or rest."""
        if cid not in self._targets:
            names = column_targets(paths.class_name(cid), self.classes, self.aggregates)
            self._targets[cid] = [self._index[name] for name in names]
        return self._targets[cid]

    def table(self):
        """(max targets, class count) uint32: slot ``k`` of each class id, or ``UNMAPPED``."""
        targets = [self.targets(cid) for cid in range(self.n_classes)]
        table = np.full((max(map(len, targets)), self.n_classes), UNMAPPED, np.uint32)
        for cid, slots in enumerate(targets):
            table[:len(slots), cid] = slots
        return table

    def channels(self, sums, n, shape):
        """``<column>.Y`` images (H, W) float32 from (slots, pixels) luminance sums over ``n`` samples."""
        return {f"{column}.{LUMINANCE}": (sums[slot] / max(n, 1)).astype(np.float32).reshape(shape)
                for slot, column in enumerate(self.columns)}


class FullClassSums:
    """Class id -> (pixels, 3) float32 sum over iterations, made when a class first appears."""

    def __init__(self, n_pixels):
        self.n_pixels = n_pixels
        self._sums = {}

    def _of(self, cid):
        if cid not in self._sums:
            self._sums[cid] = np.zeros((self.n_pixels, 3), np.float32)
        return self._sums[cid]

    def add_pairs(self, cid, pixels, rgb):
        np.add.at(self._of(cid), pixels, rgb)

    def add_image(self, cid, rgb):
        self._of(cid)[:] += rgb

    def channels(self, n, shape):
        out = {}
        for cid in sorted(self._sums):
            name = paths.class_name(cid)
            for i, comp in enumerate("RGB"):
                out[paths.class_channel(name, comp)] = (self._sums[cid][:, i] / np.float32(max(n, 1))).reshape(shape)
        return out


class ReducedClassSums:
    """The same operations into a ``ReducedColumns`` layout: luminance only, memory set by the model."""

    def __init__(self, n_pixels, names, max_length):
        self.columns = ReducedColumns(names, max_length)
        self._sums = np.zeros((len(self.columns.columns), n_pixels), np.float32)

    def add_pairs(self, cid, pixels, rgb):
        luminance = rgb @ REC709
        for slot in self.columns.targets(cid):
            np.add.at(self._sums[slot], pixels, luminance)

    def add_image(self, cid, rgb):
        luminance = rgb @ REC709
        for slot in self.columns.targets(cid):
            self._sums[slot] += luminance

    def channels(self, n, shape):
        return self.columns.channels(self._sums, n, shape)


def class_sums(n_pixels, max_length, columns=None):
    """``FullClassSums`` when ``columns`` is None, else ``ReducedClassSums`` for those feature names."""
    return FullClassSums(n_pixels) if columns is None else ReducedClassSums(n_pixels, columns, max_length)
