"""Train the blend forest: the one train-and-save (CLI ``train``, the service's train job, the
training-set builder) and the forest's weights for one capture."""

import sys
import time

from addon.core.blend import masked_weights
from addon.core.features import feature_matrix
from trainer.data.dataset import training_set

# Sample weights above this quantile are cut to it (``BlendForest.weight_cap``): uncapped, the
# bundled set's heaviest 1% carried 41% of the weight (docs/leaf_target.md).
WEIGHT_CAP = 0.99


def train_forest(dataset, scenes, max_pixels_per_capture=4096, seed=0, cache=None, weight_cap=WEIGHT_CAP):
    """A fitted ``BlendForest`` and its feature names, from the captures of ``scenes``; samples are
    weighted by what a wrong weight costs there (``trainer.data.dataset.sample_weights``), capped at
    the ``weight_cap`` quantile; ``cache`` as in ``training_set``."""
    from trainer.learn.forest import BlendForest
    samples = training_set(dataset, scenes, max_pixels_per_capture, seed, cache=cache)
    forest = BlendForest(n_trees=5, max_depth=15, weight_cap=weight_cap, random_state=seed)
    forest.fit(samples.X, samples.y, samples.weight)
    return forest, samples.feature_names


def train_and_save(dataset, out, max_pixels_per_capture=4096, seed=0, metadata=None, on_read=None,
                   on_train=None, weight_cap=WEIGHT_CAP):
    """Train the blend forest on every scene of the dataset at ``dataset`` and save it to ``out``;
    return the metadata the model file records.

    The one implementation behind ``python -m trainer train``, the service's train job and the
    training-set builder.  The model records what it was trained on: the dataset (``metadata`` may
    name it otherwise), its scenes, algorithms and budgets per scene, the pixels per capture, the
    seed, the feature count, the training time and when; ``metadata`` adds to it; the forest's own
    metadata holds the sample-weight cap and the effective sample size before and after it, which
    the training log (stderr) also gives.  ``on_read(path)`` is called before each image is read
    and ``on_train(scene_count)`` before the fit (the train job's progress and cancel points).
    """
    from addon.core.model import save_model
    from trainer.data.dataset import Dataset
    opened = Dataset.open(dataset, on_read=on_read)
    if on_train is not None:
        on_train(len(opened.scenes))
    start = time.perf_counter()
    forest, names = train_forest(opened, opened.scenes, max_pixels_per_capture, seed, weight_cap=weight_cap)
    print(weight_log_line(forest), file=sys.stderr, flush=True)
    record = {"dataset": str(dataset), "scenes": opened.scenes, "algorithms": opened.algorithms,
              "budgets": {scene: opened.budgets(scene) for scene in opened.scenes},
              "max_pixels_per_capture": int(max_pixels_per_capture), "seed": int(seed),
              "feature_columns": len(names), "train_s": time.perf_counter() - start,
              "created": time.time(), **(metadata or {})}
    save_model(out, forest.to_model(names, record).compacted())
    return record


def weight_log_line(forest):
    """The training log's line on a fitted forest's sample weights: cap, effective sample size and the
    heaviest 1%'s share, before and after the cap."""
    summary, n = forest.weight_summary_, forest.n_samples_
    before, after = summary["before"], summary["after"]
    return (f"sample weights capped at the {forest.weight_cap:g} quantile ({summary['cap']:.4g}): effective "
            f"sample size {before['effective_sample_fraction'] * n:.0f} -> {after['effective_sample_fraction'] * n:.0f} "
            f"of {n}, heaviest 1% carry {before['top_percent_share']:.0%} -> {after['top_percent_share']:.0%}")


def forest_weights(forest, names, capture):
    """Per-pixel weights the forest predicts for a capture, 0.5 where it has no features."""
    columns, valid = capture.features()
    return masked_weights(forest.predict(feature_matrix(columns, names)), valid)

