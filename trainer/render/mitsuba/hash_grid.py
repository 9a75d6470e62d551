"""Fixed-radius neighbours between SPPM's visible points and its photons: a hash grid in Dr.Jit.

Chosen over scipy's ``cKDTree`` by measurement (docs/sppm.md): both find exactly the same pairs,
and the grid, built over the visible points in numpy and walked by the photons in Dr.Jit, was
about 3x faster.
"""

import drjit as dr
import mitsuba as mi
import numpy as np

from trainer.render import mitsuba as _variant  # noqa: F401  (selects llvm_ad_rgb)


def cell_hash(cell):
    """Spatial hash of integer cells (Teschner et al. 2003), the same bits in numpy and Dr.Jit."""
    return (cell[0] * 73856093) ^ (cell[1] * 19349663) ^ (cell[2] * 83492791)


# Pairs per gather chunk: the Dr.Jit gathers of a pair (interaction, BSDF, throughput, photon)
# take a few hundred bytes, so a chunk stays near a quarter of a gigabyte at most (2M pairs made
# the gather the peak of a 1080p job's service).
MAX_PAIRS = 500_000


class HashGrid:
    """Fixed-radius neighbours between visible points and photons: a hash grid in Dr.Jit.

    The visible points (one per pixel) are bucketed by cell in numpy; each photon then walks the
    2x2x2 cells that can hold a point within the largest radius, in one Dr.Jit kernel that counts
    its pairs and, after a prefix sum, a second one that writes them, chunk by chunk of photons.  A point is taken only from
    its own cell (so colliding hashes never count it twice) and only within its own radius.
    """

    # Cells a little wider than the search diameter keep a photon's search box within 2 cells
    # per axis despite float32 rounding.
    _CELL = 2.01
    _REACH = 1.001

    def pairs(self, position, pixels, radius, photons, max_pairs=None):
        """(pixel, photon) index pairs closer than the pixel's radius, as numpy int64 arrays, in
        chunks of consecutive photons holding at most ``max_pairs`` pairs each (``MAX_PAIRS``; a
        chunk is never less than one photon): the memory of a gather is bounded however wide the
        radius and however many photons land near the visible points."""
        max_pairs = MAX_PAIRS if max_pairs is None else int(max_pairs)
        if len(pixels) == 0:
            return
        reach = float(radius[pixels].max())
        size = self._CELL * reach
        points = dr.gather(mi.Point3f, position, mi.UInt32(pixels.astype(np.uint32)))
        lo = mi.Point3f(*(dr.min(points[c]) - size for c in range(3)))
        grid = self._build(points, pixels, radius, lo, size)
        grid.update(photons=photons, reach=dr.opaque(mi.Float, self._REACH * reach))
        counts_dr = self._walk(grid, write=False)
        dr.eval(counts_dr)
        counts = np.array(counts_dr, dtype=np.int64)  # a copy: nothing below points into Dr.Jit's memory
        ends = np.cumsum(counts)  # pairs of photons 0..i
        start = 0
        while start < len(counts):
            before = ends[start - 1] if start else 0
            stop = max(int(np.searchsorted(ends, before + max_pairs, side="right")), start + 1)
            total = int(ends[stop - 1] - before)
            if total:
                # Offsets and limits stay Dr.Jit arrays: no kernel reads a temporary numpy buffer.
                lanes = dr.arange(mi.UInt32, start, stop)
                limit = dr.gather(mi.UInt32, counts_dr, lanes)
                grid.update(photons=dr.gather(mi.Point3f, photons, lanes), offsets=dr.prefix_sum(limit),
                            limit=limit, pair_vp=dr.zeros(mi.UInt32, total), pair_ph=dr.zeros(mi.UInt32, total))
                self._walk(grid, write=True)
                pair_vp, pair_ph = grid["pair_vp"], grid["pair_ph"]
                dr.eval(pair_vp, pair_ph)
                yield np.array(pair_vp, dtype=np.int64), np.array(pair_ph, dtype=np.int64) + start
            start = stop

    def _build(self, points, pixels, radius, lo, size):
        cell = mi.Vector3i(dr.floor((points - lo) / dr.opaque(mi.Float, size)))
        cells = np.stack([np.asarray(cell[c]) for c in range(3)]).astype(np.uint32)
        table = 1 << int(np.ceil(np.log2(2 * len(pixels))))
        key = cell_hash(cells) & np.uint32(table - 1)
        order = np.argsort(key, kind="stable")
        start = np.zeros(table + 1, np.uint32)
        np.cumsum(np.bincount(key, minlength=table), out=start[1:])
        sorted_cells = cells[:, order].astype(np.int32)
        sorted_pixels = pixels[order].astype(np.uint32)
        r2 = (radius[pixels[order]] ** 2).astype(np.float32)
        order = order.astype(np.uint32)
        return {"_numpy": (start, sorted_cells, sorted_pixels, r2, order),  # alive as long as the grid
                "lo": lo, "size": dr.opaque(mi.Float, size), "mask": dr.opaque(mi.UInt32, table - 1),
                "start": mi.UInt32(start), "pixel": mi.UInt32(sorted_pixels),
                "cell": mi.Vector3i(*(mi.Int32(sorted_cells[c]) for c in range(3))),
                "point": dr.gather(mi.Point3f, points, mi.UInt32(order)),
                "r2": mi.Float(r2)}

    @dr.syntax
    def _walk(self, grid, write):
        # One loop over (neighbour cell, bucket entry): a loop per cell would be launched as one
        # kernel per cell, each recomputing the counts of the cells before it.
        p = grid["photons"]
        lane = dr.arange(mi.UInt32, dr.width(p))
        first = mi.Vector3i(dr.floor((p - grid["reach"] - grid["lo"]) / grid["size"]))
        base = grid["offsets"] if write else mi.UInt32(0)
        count = mi.UInt32(0)
        neighbour = mi.UInt32(0)
        cell = mi.Vector3i(first)
        j = mi.UInt32(0)
        end = mi.UInt32(0)
        while (neighbour < 8) | (j < end):
            # --- bucket exhausted: move to the next of the 2x2x2 cells
            advance = j >= end
            step = mi.Vector3i(mi.Int32(neighbour & 1), mi.Int32((neighbour >> 1) & 1),
                               mi.Int32(neighbour >> 2))
            cell = dr.select(advance, first + step, cell)
            key = mi.UInt32(cell_hash(mi.Vector3u(cell))) & grid["mask"]
            j = dr.select(advance, dr.gather(mi.UInt32, grid["start"], key, advance), j)
            end = dr.select(advance, dr.gather(mi.UInt32, grid["start"], key + 1, advance), end)
            neighbour = dr.select(advance, neighbour + 1, neighbour)
            # --- one candidate: in its own cell and within its own radius
            test = ~advance & (j < end)
            q = dr.gather(mi.Point3f, grid["point"], j, test)
            hit = (test & dr.all(dr.gather(mi.Vector3i, grid["cell"], j, test) == cell)
                   & (dr.squared_norm(q - p) <= dr.gather(mi.Float, grid["r2"], j, test)))
            if write:
                # A photon writes at most the pairs it counted: its slots end where the next begin.
                keep = hit & (count < grid["limit"])
                pixel = dr.gather(mi.UInt32, grid["pixel"], j, keep)
                dr.scatter(grid["pair_vp"], pixel, base + count, keep)
                dr.scatter(grid["pair_ph"], lane, base + count, keep)
            count = dr.select(hit, count + 1, count)
            j = dr.select(test, j + 1, j)
        return count
