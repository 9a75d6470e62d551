"""Per-pixel blending of two renders: the optimal weight of eq. 8, the blend itself, the
inverse-variance baseline, and the 0.5 fallback for pixels without features.

A weight ``w`` is the share of algorithm A: ``blend = w * Ia + (1 - w) * Ib``.  All arithmetic is
float64 (a 1e30 pixel squared or subtracted stays finite).  Defined cases:

| case (per pixel, per channel for RGB arrays) | ``optimal_weights``      | ``blend``                 |
|---|---|---|
| Ia, Ib, I finite, Ia != Ib                   | clamp((I-Ib)/(Ia-Ib), 0, 1) | w Ia + (1-w) Ib        |
| Ia == Ib (all-black pixels included)         | 0.5                       | Ia                        |
| only Ia non-finite (NaN, +-Inf)              | 0 (all B)                 | Ib, whatever w            |
| only Ib non-finite                           | 1 (all A)                 | Ia, whatever w            |
| both non-finite                              | 0.5                       | w Ia + (1-w) Ib (IEEE: stays non-finite) |
| reference I non-finite                       | 0.5                       |                           |

Negative values (signed estimators) are ordinary numbers in the formula.  With the default
``per_channel=False`` weights are computed on luminance and one weight per pixel blends R, G, B; the
luminance of the blend is then exactly the blend of the luminances, so eq. 8 holds for luminance.

``firefly_weights`` is the rule applied to every predicted weight map (issue 17, "robust blends"): a
pixel that is a firefly in one render and not in the other takes the other render (see there).
"""

import numpy as np

from .features import REC709, luminance


def _as_signal(image, per_channel):
    image = np.asarray(image, dtype=np.float64)
    return image if per_channel else luminance(image)


def optimal_weights(I, Ia, Ib, per_channel=False):
    """w_opt = clamp((I - Ib) / (Ia - Ib), 0, 1) of (..., 3) RGB images; (...) or (..., 3)."""
    I, Ia, Ib = (_as_signal(x, per_channel) for x in (I, Ia, Ib))
    ok_a, ok_b = np.isfinite(Ia), np.isfinite(Ib)
    both = ok_a & ok_b & np.isfinite(I) & (Ia != Ib)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        ratio = np.clip((I - Ib) / np.where(both, Ia - Ib, 1.0), 0.0, 1.0)
    w = np.where(both, ratio, 0.5)
    w = np.where(ok_a & ~ok_b, 1.0, w)
    return np.where(~ok_a & ok_b, 0.0, w)


def optimal_ratio(I, Ia, Ib):
    """The unclamped luminance ratio (I - Ib) / (Ia - Ib) where ``weight_defined``, NaN elsewhere
    (inf where the quotient overflows): the training target of the exact leaf (``trainer/learn/forest.py``)."""
    I, Ia, Ib = (luminance(x) for x in (I, Ia, Ib))
    defined = np.isfinite(I) & np.isfinite(Ia) & np.isfinite(Ib) & (Ia != Ib)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return np.where(defined, (I - Ib) / np.where(defined, Ia - Ib, 1.0), np.nan)


def weight_defined(I, Ia, Ib):
    """Pixels whose luminance w_opt carries information: all finite and Ia != Ib (training targets)."""
    I, Ia, Ib = (luminance(x) for x in (I, Ia, Ib))
    return np.isfinite(I) & np.isfinite(Ia) & np.isfinite(Ib) & (Ia != Ib)


def blend(w, Ia, Ib):
    """w * Ia + (1 - w) * Ib of (..., 3) images with (...) or (..., 3) weights, as float32.

    A non-finite estimate is replaced by the other one, matching ``optimal_weights``.
    """
    Ia, Ib = np.asarray(Ia, dtype=np.float64), np.asarray(Ib, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    if w.ndim == Ia.ndim - 1:
        w = w[..., None]
    with np.errstate(invalid="ignore", over="ignore"):
        mixed = w * Ia + (1.0 - w) * Ib
    ok_a, ok_b = np.isfinite(Ia), np.isfinite(Ib)
    mixed = np.where(ok_a & ~ok_b, Ia, mixed)
    mixed = np.where(~ok_a & ok_b, Ib, mixed)
    return mixed.astype(np.float32)


def _clean_variance(var):
    """NaN, negative or infinite variance: nothing known about the estimate, i.e. infinite."""
    var = np.asarray(var, dtype=np.float64)
    return np.where(np.isfinite(var) & (var >= 0), var, np.inf)


def inverse_variance_weights(var_a, var_b, per_channel=False):
    """w = var_b / (var_a + var_b) from (..., 3) per-pixel variances of the two estimates.

    On luminance (default) the variance of Y is sum(c_i^2 var_i), treating channel noise as
    independent.  Both zero or both unknown (NaN / Inf / negative) -> 0.5; one unknown -> all
    weight to the other; one zero -> all weight to it.
    """
    var_a, var_b = (_clean_variance(v) for v in (var_a, var_b))
    if not per_channel:
        var_a, var_b = (v @ REC709 ** 2 for v in (var_a, var_b))
    inf_a, inf_b = np.isinf(var_a), np.isinf(var_b)
    total = var_a + var_b
    regular = ~inf_a & ~inf_b & (total > 0)
    w = np.where(regular, var_b / np.where(regular, total, 1.0), 0.5)
    w = np.where(inf_a & ~inf_b, 0.0, w)
    return np.where(~inf_a & inf_b, 1.0, w)


def masked_weights(predicted, valid):
    """Predicted weights clipped to [0, 1], with 0.5 where a pixel had no feature information."""
    predicted = np.asarray(predicted, dtype=np.float64).reshape(np.shape(valid))
    finite = np.isfinite(predicted)
    return np.where(valid & finite, np.clip(np.where(finite, predicted, 0.5), 0.0, 1.0), 0.5).astype(np.float32)


# A firefly: a pixel's luminance above FIREFLY_FACTOR x the median of its 8 neighbours' (and above
# FIREFLY_FACTOR x FIREFLY_FLOOR x the image median, so that noise on black is not one).  10 was
# chosen before it was measured; measured on the 256x256 leave-one-out only (docs/leaf_target.md).
FIREFLY_FACTOR = 10.0
FIREFLY_FLOOR = 1e-3
_FIREFLY_ROWS = 256  # rows per block: the 8 neighbours of a block are 8 float32 copies of it


# Batcher's 19 compare-exchanges that sort 8 values: elementwise on whole blocks, far faster than
# numpy's partition across 8 stacked copies (1920x1080: 0.04 s against 0.3 s a render).
_SORT8 = ((0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (1, 2), (5, 6), (0, 4), (3, 7),
          (1, 5), (2, 6), (1, 4), (3, 6), (2, 4), (3, 5), (3, 4))


def fireflies(Y, floor):
    """(H, W) bool: pixels of the (H, W) luminance ``Y`` (finite, float32) above ``FIREFLY_FACTOR`` x
    max(the median of their 8 neighbours, ``floor``); an image edge repeats its edge pixels."""
    height, width = Y.shape
    padded = np.pad(Y, 1, mode="edge")
    out = np.zeros(Y.shape, bool)
    for top in range(0, height, _FIREFLY_ROWS):
        rows = min(_FIREFLY_ROWS, height - top)
        v = [padded[top + 1 + dy:top + 1 + dy + rows, 1 + dx:1 + dx + width]
             for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
        for i, j in _SORT8:
            v[i], v[j] = np.minimum(v[i], v[j]), np.maximum(v[i], v[j])
        median = np.float32(0.5) * (v[3] + v[4])
        out[top:top + rows] = Y[top:top + rows] > np.float32(FIREFLY_FACTOR) * np.maximum(median, floor)
    return out


def firefly_weights(w, Ia, Ib, valid=None):
    """The weights ``w`` (H, W) with 0 (all B) where A has a firefly and B not, 1 (all A) where B has
    one and A not, elsewhere unchanged, and pixels outside ``valid`` (no feature information) kept.

    A firefly carries a whole rare path's energy in one pixel; where the other render is smooth there
    the blend takes it (the forest's weights leak fireflies through small weights).  Luminance decides;
    NaN and +-Inf (and a luminance beyond float32's range) count as 0 (``blend`` already takes the
    other render there), negative values are never fireflies, 1e30 is a number like any other; an
    all-black pair has none.  ``floor`` is ``FIREFLY_FLOOR`` x the larger of the two images' median
    luminance (the smallest positive float32 when both are <= 0).
    """
    w = np.asarray(w, dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # float32 (fast): beyond ~1e38 a sum is inf, counted as 0
        Ya, Yb = (np.asarray(x, np.float32) @ REC709.astype(np.float32) for x in (Ia, Ib))
    Ya, Yb = (np.where(np.isfinite(Y), Y, np.float32(0.0)) for Y in (Ya, Yb))
    if Ya.shape != w.shape or Yb.shape != w.shape:
        raise ValueError(f"weights {w.shape} and renders {Ya.shape}, {Yb.shape} must cover the same pixels")
    if not w.size:
        return w
    floor = np.float32(FIREFLY_FLOOR * max(float(np.median(Ya)), float(np.median(Yb))))
    floor = max(floor, np.finfo(np.float32).tiny)
    in_a, in_b = fireflies(Ya, floor), fireflies(Yb, floor)
    ruled = np.where(in_a & ~in_b, np.float32(0.0), np.where(in_b & ~in_a, np.float32(1.0), w))
    return ruled if valid is None else np.where(np.asarray(valid, bool).reshape(w.shape), ruled, w)
