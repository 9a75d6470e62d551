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
