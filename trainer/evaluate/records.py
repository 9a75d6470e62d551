"""Error records of the blending methods on a scene's captures, and the ratios condensed from them.

Budgets pair up as in the paper's equal-time comparison: a blend "at budget T" uses A rendered for
T and B rendered for T, so it cost ``total_time = 2T``.  "A alone" and "B alone" are given that whole
time: the dataset's renders at budget 2T (same run index); where 2T is not in the dataset they are
left out.  Methods:

| method | image |
|---|---|
| ``a_full``, ``b_full`` | A or B alone at budget 2T |
| ``average`` | 0.5 (A_T + B_T) |
| ``inverse_variance`` | weights var_B / (var_A + var_B) from ``variance.R/G/B`` channels if both renders have them, else the per-pixel variance across the runs at T (needs 2+ runs) |
| ``forest`` | weights predicted by a forest trained on the other scenes (0.5 where no features) |
| ``oracle`` | w_opt from the reference, per run (a bound, not a method) |
| ``expected_optimal`` | the one weight map best for every run of a budget (``expected_optimal_weights``): the ceiling of any per-pixel blend (a bound, not a method) |

Errors over all pixels and channels, against the reference ``I``:
``rmse = sqrt(mean((x - I)^2))`` and ``relmse = mean((x - I)^2 / (I^2 + 1e-2))``, computed in float64;
pixels with a non-finite reference are left out, a non-finite estimate makes the error infinite.
Each figure is the mean over the runs at that budget.  ``per_scene_ratios`` condenses the records to one
ratio per scene (the geometric mean over its budgets), the figures the benches report.
"""

import numpy as np

from addon.core.blend import blend, inverse_variance_weights, optimal_weights
from addon.core.features import luminance
from trainer.data.dataset import RELMSE_EPSILON
from trainer.learn.train import forest_weights

METHODS = ("a_full", "b_full", "average", "inverse_variance", "forest", "oracle", "expected_optimal")

FIELDS = ("scene", "budget", "total_time", "method", "rmse", "relmse", "runs")



def errors(x, I):
    """(rmse, relmse) of an estimate against the reference, see the module docstring."""
    x, I = np.asarray(x, dtype=np.float64), np.asarray(I, dtype=np.float64)
    keep = np.isfinite(I)
    with np.errstate(over="ignore", invalid="ignore"):
        sq = (x[keep] - I[keep]) ** 2
        sq = np.where(np.isnan(sq), np.inf, sq)
        return float(np.sqrt(sq.mean())), float((sq / (I[keep] ** 2 + RELMSE_EPSILON)).mean())


def _variance_weights(captures):
    first = captures[0]
    names = [f"variance.{c}" for c in "RGB"]
    if all(n in first.a.channels and n in first.b.channels for n in names):
        stack = lambda image: np.stack([image.channels[n] for n in names], axis=-1)
        return [inverse_variance_weights(stack(c.a), stack(c.b)) for c in captures]
    if len(captures) < 2:
        return None
    var_a = np.var([c.rgb_a for c in captures], axis=0, ddof=1)
    var_b = np.var([c.rgb_b for c in captures], axis=0, ddof=1)
    return [inverse_variance_weights(var_a, var_b)] * len(captures)


def expected_optimal_weights(I, a_runs, b_runs):
    """(H, W) weights of a reference (H, W, 3) and the runs (R, H, W, 3) of A and B minimising the
    squared luminance error summed over the runs, ``clamp(sum_r (I - Ib_r)(Ia_r - Ib_r) / sum_r
    (Ia_r - Ib_r)^2, 0, 1)``: no weight map shared by the runs does better.  Pixels where every run
    has Ia == Ib (or a non-finite value) get 0.5."""
    I = luminance(I)[None]
    a, b = luminance(a_runs), luminance(b_runs)
    with np.errstate(invalid="ignore", over="ignore"):
        ok = np.isfinite(a) & np.isfinite(b) & np.isfinite(I)
        d = np.where(ok, a - b, 0.0)
        numerator = np.sum(np.where(ok, (I - b) * d, 0.0), axis=0)
        denominator = np.sum(d * d, axis=0)
    defined = (denominator > 0) & np.isfinite(denominator) & np.isfinite(numerator)
    ratio = np.divide(numerator, denominator, out=np.full(denominator.shape, 0.5), where=defined)
    return np.clip(ratio, 0.0, 1.0)


def scene_errors(dataset, scene, forest, names):
    """Error records of every method at every budget of one scene."""
    records = []
    budgets = dataset.budgets(scene)
    for budget in budgets:
        captures = [dataset.load(scene, budget, run) for run in dataset.runs(scene, budget)]
        shared = expected_optimal_weights(captures[0].reference, np.array([c.rgb_a for c in captures]),
                                          np.array([c.rgb_b for c in captures]))
        images = {
            "average": [blend(0.5, c.rgb_a, c.rgb_b) for c in captures],
            "forest": [blend(forest_weights(forest, names, c), c.rgb_a, c.rgb_b) for c in captures],
            "oracle": [blend(optimal_weights(c.reference, c.rgb_a, c.rgb_b), c.rgb_a, c.rgb_b) for c in captures],
            "expected_optimal": [blend(shared, c.rgb_a, c.rgb_b) for c in captures],
        }
        variance_weights = _variance_weights(captures)
        if variance_weights is not None:
            images["inverse_variance"] = [blend(w, c.rgb_a, c.rgb_b) for w, c in zip(variance_weights, captures)]
        full_runs = [c.run for c in captures if 2 * budget in budgets and c.run in dataset.runs(scene, 2 * budget)]
        if full_runs:
            full = [dataset.load(scene, 2 * budget, run) for run in full_runs]
            images["a_full"], images["b_full"] = [f.rgb_a for f in full], [f.rgb_b for f in full]
        reference = captures[0].reference
        for method in METHODS:
            if method in images:
                pairs = np.array([errors(x, reference) for x in images[method]])
                records.append({"scene": scene, "budget": budget, "total_time": 2 * budget, "method": method,
                                "rmse": float(pairs[:, 0].mean()), "relmse": float(pairs[:, 1].mean()),
                                "runs": len(pairs)})
    return records


def method_table(records, metric="relmse"):
    """{(scene, budget): {method: error}} of error records."""
    table = {}
    for r in records:
        table.setdefault((r["scene"], r["budget"]), {})[r["method"]] = r[metric]
    return table


def scaled(records, metric="relmse"):
    """{(scene, budget): {method: error / average's error}}, the paper's scaled chart data."""
    return {key: {m: e / row["average"] if row["average"] > 0 else float("nan") for m, e in row.items()}
            for key, row in method_table(records, metric).items()}


def per_scene_ratios(records, numerator, denominator, full_time_only=False):
    """{scene: geometric mean over budgets of relMSE(numerator) / relMSE(denominator)}.

    ``denominator`` may be ``"worse"`` or ``"better"``: the worse / better of a_full and b_full
    (budgets with both only); ``full_time_only`` keeps only those budgets for any denominator.
    """
    logs = {}
    for (scene, _), row in method_table(records).items():
        full = [row[m] for m in ("a_full", "b_full") if m in row]
        if denominator in ("worse", "better"):
            if len(full) < 2:
                continue
            base = max(full) if denominator == "worse" else min(full)
        elif denominator in row and numerator in row and (len(full) == 2 or not full_time_only):
            base = row[denominator]
        else:
            continue
        logs.setdefault(scene, []).append(np.log(row[numerator] / base) if base > 0 else np.inf)
    return {scene: float(np.exp(np.mean(values))) for scene, values in logs.items()}

