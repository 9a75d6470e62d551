"""Sparse (pixel, Heckbert class) accumulation shared by class-tagging integrators.

Every class-tagged contribution is scatter-added into a float32 Dr.Jit buffer laid out as
(slot, pixel, RGB), where a *slot* is the compact index of a class that has occurred so far
(``ClassSlots``: a table over all ``2**L - 1`` class ids, so a lookup is one gather).  Growing
the slots appends zeros at the end of the buffer.  A contribution whose class has no slot yet is
appended to a per-pass overflow list (``dr.scatter_inc``); ``Accumulator.commit`` gives those
classes slots and adds the list.  Only if the list overflows (typically in the first pass) are
the slots grown and the pass traced again with the same seed, adding only the new slots'
contributions: nothing is lost or counted twice, and the cost of a scatter never depends on the
number of classes.  A reduced render (``columns``, trainer/render/columns.py) has a fixed table
instead, up to a few slots per class of one luminance value each, and never overflows.  Per-pixel sums of the samples and of their squares (for the variance) come
from per-pass buffers folded into float64 numpy totals; the class buffer is folded into float64
every ``FLUSH_PASSES`` passes, so float32 round-off cannot build up over long renders.
"""

import drjit as dr
import mitsuba as mi
import numpy as np

from addon.core import paths
from addon.core.features import REC709
from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)
from trainer.render.columns import UNMAPPED, ReducedColumns

COMPONENTS = ("R", "G", "B")
FLUSH_PASSES = 64
F32_MAX = float(np.finfo(np.float32).max)
# The automatic mode picks a per-thread expanded copy for small targets and bakes the target
# size into the kernel: every growth of the slot table would then recompile the tracer.
REDUCE_MODE = dr.ReduceMode.Local


class ClassSlots:
    """Compact, growing mapping from Heckbert class id to a slot of the (slot, pixel) buffer."""

    def __init__(self, max_length):
        self.n_classes = paths.class_count(max_length)
        self.ids = []                      # class id of each slot, in slot order
        self._table = None

    @property
    def n_slots(self):
        return len(self.ids)

    def table(self):
        """Dr.Jit UInt32 table over all class ids: its slot, or UNMAPPED."""
        if self._table is None:
            host = np.full(self.n_classes, UNMAPPED, dtype=np.uint32)
            host[self.ids] = np.arange(len(self.ids), dtype=np.uint32)
            self._table = mi.UInt32(host)
        return self._table

    def add(self, class_ids):
        """Give a slot to every class in ``class_ids`` that has none; True if any was added."""
        new = sorted(set(int(c) for c in class_ids) - set(self.ids))
        if new:
            self.ids += new
            self._table = None
        return bool(new)


class PassBuffers:
    """What one pass scatters into: the shared class buffer, sample sums, an overflow list.

    ``first_slot``: contributions to slots below it are skipped (a re-traced pass adds only the
    slots its first trace could not); ``count_samples`` is False when re-tracing for the same
    reason.  ``sites``: number of ``add`` calls traced into one loop body (each needs its own
    overflow counter: a symbolic loop may increment a counter only once).
    """

    def __init__(self, accumulator, capacity, sites, first_slot=0, count_samples=True):
        n_pixels = accumulator.n_pixels
        self.n_pixels = n_pixels
        self.table = accumulator.table()
        self.targets, self.n_ids = accumulator.targets, accumulator.slots.n_classes
        self.classes = accumulator.class_buffer
        self.first_slot = dr.opaque(mi.UInt32, first_slot)
        self.count_samples = count_samples
        # float64: the square of a 1e30 sample overflows float32 (and a float32 variance is inf).
        self.total = dr.zeros(mi.Float64, n_pixels * 3)
        self.total_sq = dr.zeros(mi.Float64, n_pixels * 3)
        self.capacity = int(capacity)
        self.counts = [dr.zeros(mi.UInt32, 1) for _ in range(sites)]
        self.over_pixel = dr.empty(mi.UInt32, self.capacity * sites)
        self.over_class = dr.empty(mi.UInt32, self.capacity * sites)
        self.over_value = dr.empty(mi.Float, self.capacity * sites * 3)

    # The Dr.Jit arrays of a pass, and the plain values that shape its kernels: what a frozen
    # (``dr.freeze``) trace function takes as input and gives back.
    ARRAYS = ("table", "classes", "first_slot", "total", "total_sq", "counts", "over_pixel",
              "over_class", "over_value")
    STATIC = ("n_pixels", "capacity", "count_samples", "targets", "n_ids")

    def state(self):
        return ({k: getattr(self, k) for k in self.ARRAYS},
                tuple(getattr(self, k) for k in self.STATIC))

    @classmethod
    def view(cls, arrays, static):
        """PassBuffers over given arrays (inside a frozen function)."""
        buffers = cls.__new__(cls)
        buffers.update(arrays)
        for key, value in zip(cls.STATIC, static):
            setattr(buffers, key, value)
        return buffers

    def update(self, arrays):
        for key in self.ARRAYS:
            setattr(self, key, arrays[key])

    def add(self, pixel, class_id, value, active, site=0):
        """Scatter one class-tagged contribution (usable inside a symbolic loop)."""
        active = mi.Bool(active) & (dr.max(value) > 0.0)
        if self.targets:
            self._add_reduced(pixel, class_id, value, active)
            return
        slot = dr.gather(mi.UInt32, self.table, class_id, active)
        mapped = active & (slot != UNMAPPED)
        dr.scatter_reduce(dr.ReduceOp.Add, self.classes, value,
                          slot * self.n_pixels + pixel, mapped & (slot >= self.first_slot),
                          mode=REDUCE_MODE)
        unmapped = active & (slot == UNMAPPED)
        at = dr.scatter_inc(self.counts[site], mi.UInt32(0), unmapped)
        unmapped &= at < self.capacity
        at += site * self.capacity
        dr.scatter(self.over_pixel, pixel, at, unmapped)
        dr.scatter(self.over_class, class_id, at, unmapped)
        dr.scatter(self.over_value, value, at, unmapped)

    def _add_reduced(self, pixel, class_id, value, active):
        luminance = sum(float(w) * value[c] for c, w in enumerate(REC709))
        for k in range(self.targets):
            slot = dr.gather(mi.UInt32, self.table, k * self.n_ids + class_id, active)
            dr.scatter_reduce(dr.ReduceOp.Add, self.classes, luminance, slot * self.n_pixels + pixel,
                              active & (slot != UNMAPPED), mode=REDUCE_MODE)

    def add_sample(self, pixel, value):
        """Scatter a whole sample's value (the image and its second moment)."""
        if self.count_samples:
            value = mi.Vector3d(value)
            dr.scatter_reduce(dr.ReduceOp.Add, self.total, value, pixel, mode=REDUCE_MODE)
            dr.scatter_reduce(dr.ReduceOp.Add, self.total_sq, value * value, pixel,
                              mode=REDUCE_MODE)

    def evaluate(self):
        dr.eval(self.classes, self.total, self.total_sq, self.counts, self.over_pixel,
                self.over_class, self.over_value)

    def overflow(self):
        """(overflowed, pixels, class ids, RGB values) of the contributions that had no slot."""
        counts = [int(c.numpy()[0]) for c in self.counts]
        keep = np.concatenate([np.arange(min(c, self.capacity)) + site * self.capacity
                               for site, c in enumerate(counts)]).astype(np.uint32)
        if not len(keep):
            empty = np.zeros(0, np.uint32)
            return False, empty, empty, np.zeros((0, 3), np.float32)
        idx = mi.UInt32(keep)
        pixels = dr.gather(mi.UInt32, self.over_pixel, idx).numpy()
        class_ids = dr.gather(mi.UInt32, self.over_class, idx).numpy()
        values = np.asarray(dr.gather(mi.Color3f, self.over_value, idx).numpy()).reshape(3, -1).T
        return max(counts) > self.capacity, pixels, class_ids, values


class Accumulator:
    """Running totals over passes, and the EXR channels they give."""

    def __init__(self, n_pixels, max_length, columns=None):
        self.n_pixels = n_pixels
        self.slots = ClassSlots(max_length)
        self.reduced = None if columns is None else ReducedColumns(columns, max_length)
        if self.reduced is None:
            self.targets = 0
            # Room for one slot from the start: Dr.Jit refuses to scatter into an empty array.
            self.class_buffer = dr.zeros(mi.Float, n_pixels * 3)
            self.classes = np.zeros((0, n_pixels, 3))      # float64 part of the class sums
        else:
            table = self.reduced.table()
            self.targets, self._reduced_table = table.shape[0], mi.UInt32(table.ravel())
            self.class_buffer = dr.zeros(mi.Float, len(self.reduced.columns) * n_pixels)
            self.classes = np.zeros((len(self.reduced.columns), n_pixels))
        self.total = np.zeros((n_pixels, 3))
        self.total_sq = np.zeros((n_pixels, 3))
        self.samples = 0
        self.passes = 0

    def table(self):
        """The Dr.Jit slot table a pass gathers from (a reduced one is fixed)."""
        return self.slots.table() if self.reduced is None else self._reduced_table

    def run_pass(self, trace, capacity, sites, samples_per_pixel):
        """Run ``trace(buffers)`` until its pass is fully accounted for; return the re-traces.

        ``trace`` scatters into the PassBuffers it is given (or replaces its arrays with
        ``update``, as a frozen function's outputs).
        """
        retraces, first_slot = 0, 0
        while True:
            buffers = PassBuffers(self, capacity, sites, first_slot, retraces == 0)
            trace(buffers)
            self.class_buffer = buffers.classes   # a frozen trace hands back new variables
            if retraces == 0:
                self._add_totals(buffers)
            first_slot = self._commit(buffers)
            if first_slot is None:
                break
            retraces += 1
        self.samples += samples_per_pixel
        self.passes += 1
        if self.passes % FLUSH_PASSES == 0:
            self._flush()
        return retraces

    def _add_totals(self, buffers):
        buffers.evaluate()
        self.total += buffers.total.numpy().reshape(self.n_pixels, 3)
        self.total_sq += buffers.total_sq.numpy().reshape(self.n_pixels, 3)

    def _commit(self, buffers):
        """Give the overflow list's classes slots and add it; if it overflowed, return the
        first new slot (the pass must be traced again for the slots from there on)."""
        buffers.evaluate()
        overflowed, pixels, class_ids, values = buffers.overflow()
        first_new = self.slots.n_slots
        self.slots.add(class_ids)
        self._grow()
        if overflowed:
            return first_new
        if len(class_ids):
            slot = dr.gather(mi.UInt32, self.slots.table(), mi.UInt32(class_ids))
            dr.scatter_reduce(dr.ReduceOp.Add, self.class_buffer, mi.Color3f(values.T),
                              slot * self.n_pixels + mi.UInt32(pixels))
            dr.eval(self.class_buffer)
        return None

    def _grow(self):
        if self.reduced is not None:
            return
        n_slots = self.slots.n_slots
        missing = max(n_slots, 1) * self.n_pixels * 3 - dr.width(self.class_buffer)
        if missing > 0:
            old = self.class_buffer.numpy()
            self.class_buffer = mi.Float(np.concatenate([old, np.zeros(missing, np.float32)]))
        if n_slots > len(self.classes):
            grown = np.zeros((n_slots, self.n_pixels, 3))
            grown[:len(self.classes)] = self.classes
            self.classes = grown

    def _flush(self):
        if self.slots.n_slots or self.reduced is not None:
            self.classes += self.class_buffer.numpy().reshape(self.classes.shape)
            self.class_buffer = dr.zeros(mi.Float, dr.width(self.class_buffer))

    def channels(self, width, height):
        """HxW float32 channels: R/G/B (mean), class.<C>.R/G/B, variance.R/G/B (of the mean)."""
        self._flush()
        n = max(self.samples, 1)

        def image(a):
            return np.ascontiguousarray(a.reshape(height, width), dtype=np.float32)

        mean = self.total / n
        if self.samples >= 2:
            var = np.maximum(self.total_sq / n - mean * mean, 0.0) / (n - 1)
            var = np.minimum(var, F32_MAX)   # a 1e30 image has a variance float32 cannot hold
        else:  # one sample says nothing about the spread
            var = np.full_like(mean, np.inf)
        out = {}
        for c, comp in enumerate(COMPONENTS):
            out[comp] = image(mean[:, c])
            out[paths.VARIANCE_PREFIX + comp] = image(var[:, c])
        if self.reduced is not None:
            out.update(self.reduced.channels(self.classes, self.samples, (height, width)))
        for slot, cid in enumerate(self.slots.ids):
            name = paths.class_name(cid)
            for c, comp in enumerate(COMPONENTS):
                out[paths.class_channel(name, comp)] = image(self.classes[slot, :, c] / n)
        return out
