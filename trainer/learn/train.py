"""Train the blend forest: the one train-and-save (CLI ``train``, the service's train job, the
training-set builder) and the forest's weights for one capture.

A forest may learn from several sets at once (``Sets``: the same scenes at another resolution,
other budgets); a scene is then one scene whatever set holds it.
"""

import json
import pathlib
import sys
import time

from addon.core.blend import firefly_weights, masked_weights
from addon.core.features import feature_matrix
from trainer.data.dataset import Dataset, DatasetError, training_set

# Sample weights above this quantile are cut to it (``BlendForest.weight_cap``): uncapped, the
# bundled set's heaviest 1% carried 41% of the weight (docs/leaf_target.md).
WEIGHT_CAP = 0.99


class Sets:
    """Several datasets of one pair read as one training source (what ``training_set`` reads:
    ``scenes``, ``captures``, ``root``).  A scene is the same scene in every set that holds it, so
    its captures are those of all of them, and a scene left out is left out of every set."""

    def __init__(self, datasets):
        self.sets = tuple(datasets)
        if not self.sets:
            raise DatasetError("no dataset to train on")
        pairs = {json.dumps(dataset.algorithms, sort_keys=True) for dataset in self.sets}
        if len(pairs) > 1:
            raise DatasetError("sets of different algorithm pairs cannot train one forest: " +
                               ", ".join(f"{dataset.root} {dataset.algorithms}" for dataset in self.sets))
        self.algorithms = self.sets[0].algorithms
        # Only for messages (``training_set`` names ``root / index.json``).
        self.root = pathlib.Path(" + ".join(str(dataset.root) for dataset in self.sets))

    @property
    def scenes(self):
        return sorted(set().union(*(dataset.scenes for dataset in self.sets)))

    def holding(self, scene):
        """The sets that hold ``scene``, in the given order (at least one)."""
        found = [dataset for dataset in self.sets if scene in dataset.scenes]
        if not found:
            raise DatasetError(f"{self.root}: no scene {scene!r}; scenes: {', '.join(self.scenes)}")
        return found

    def budgets(self, scene):
        return sorted({budget for dataset in self.holding(scene) for budget in dataset.budgets(scene)})

    def captures(self, scenes=None):
        """Every capture of the given scenes (default all) from every set holding it, one at a time."""
        for scene in self.scenes if scenes is None else scenes:
            for dataset in self.holding(scene):
                yield from dataset.captures([scene])

    def fewest_pixels(self, scenes):
        """The pixel count of the smallest capture of ``scenes`` (a set's captures are its references' size)."""
        sizes = [dataset.reference(scene).shape[:2] for scene in scenes for dataset in self.holding(scene)]
        if not sizes:
            raise DatasetError(f"{self.root}: no scene to train on")
        return min(height * width for height, width in sizes)


def as_sets(datasets):
    """``Sets`` of one opened dataset, of a sequence of them, or the ``Sets`` given."""
    if isinstance(datasets, Sets):
        return datasets
    return Sets([datasets] if isinstance(datasets, Dataset) else datasets)


def pixels_per_capture(sets, scenes, max_pixels_per_capture):
    """Samples each capture gives: ``max_pixels_per_capture``, but no more than the smallest capture
    of ``scenes`` has pixels, so that every capture (one scene, budget and run) weighs the same
    whatever its resolution: uncapped, a 256x256 capture would give 64 times a 32x32 one's samples,
    and a cap above 1024 would still give it more.  One resolution: the cap alone, as before."""
    return min(int(max_pixels_per_capture), sets.fewest_pixels(scenes))


def train_forest(datasets, scenes, max_pixels_per_capture=4096, seed=0, cache=None, weight_cap=WEIGHT_CAP):
    """A fitted ``BlendForest`` and its feature names, from the captures of ``scenes`` in one dataset
    or several (``Sets``: each scene's captures from every set holding it, ``pixels_per_capture``
    each); samples are weighted by what a wrong weight costs there
    (``trainer.data.dataset.sample_weights``), capped at the ``weight_cap`` quantile; ``cache`` as in
    ``training_set`` (for one ``Sets`` only: its keys name scenes, not sets)."""
    from trainer.learn.forest import BlendForest
    sets = as_sets(datasets)
    samples = training_set(sets, scenes, pixels_per_capture(sets, scenes, max_pixels_per_capture), seed,
                           cache=cache)
    forest = BlendForest(n_trees=5, max_depth=15, weight_cap=weight_cap, random_state=seed)
    forest.fit(samples.X, samples.y, samples.weight)
    return forest, samples.feature_names


def train_and_save(dataset, out, max_pixels_per_capture=4096, seed=0, metadata=None, on_read=None,
                   on_train=None, weight_cap=WEIGHT_CAP):
    """Train the blend forest on every scene of the dataset at ``dataset`` (a folder, or a list of
    folders: one forest from all of them, ``Sets``) and save it to ``out``; return the metadata the
    model file records.

    The one implementation behind ``python -m trainer train``, the service's train job and the
    training-set builder.  The model records what it was trained on: the dataset (its folder, or the
    list of them; ``metadata`` may name it otherwise), its scenes, algorithms and budgets per scene
    (over every set holding it), the pixels per capture asked for and given
    (``pixels_per_capture``), the seed, the feature count, the training time and when; ``metadata``
    adds to it; the forest's own metadata holds the sample-weight cap and the effective sample size
    before and after it, which the training log (stderr) also gives.  ``on_read(path)`` is called
    before each image is read and ``on_train(scene_count)`` before the fit (the train job's progress
    and cancel points).
    """
    from addon.core.model import save_model
    folders = [dataset] if isinstance(dataset, (str, pathlib.PurePath)) else list(dataset)
    sets = Sets([Dataset.open(folder, on_read=on_read) for folder in folders])
    if on_train is not None:
        on_train(len(sets.scenes))
    start = time.perf_counter()
    forest, names = train_forest(sets, sets.scenes, max_pixels_per_capture, seed, weight_cap=weight_cap)
    print(weight_log_line(forest), file=sys.stderr, flush=True)
    record = {"dataset": str(folders[0]) if len(folders) == 1 else [str(folder) for folder in folders],
              "scenes": sets.scenes, "algorithms": sets.algorithms,
              "budgets": {scene: sets.budgets(scene) for scene in sets.scenes},
              "max_pixels_per_capture": int(max_pixels_per_capture),
              "pixels_per_capture": pixels_per_capture(sets, sets.scenes, max_pixels_per_capture), "seed": int(seed),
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
    """Per-pixel weights the forest predicts for a capture, 0.5 where it has no features, with the
    firefly rule the add-on applies (``addon.core.blend.firefly_weights``)."""
    columns, valid = capture.features()
    return firefly_weights(masked_weights(forest.predict(feature_matrix(columns, names)), valid),
                           capture.rgb_a, capture.rgb_b, valid)

