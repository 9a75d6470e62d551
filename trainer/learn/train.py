"""Train the blend forest: the one train-and-save (CLI ``train``, the service's train job, the
training-set builder) and the forest's weights for one capture."""

import time

from addon.core.blend import masked_weights
from addon.core.features import feature_matrix
from trainer.data.dataset import training_set


def train_forest(dataset, scenes, max_pixels_per_capture=4096, seed=0, cache=None):
    """A fitted ``BlendForest`` and its feature names, from the captures of ``scenes``; samples are
    weighted by what a wrong weight costs there (``trainer.data.dataset.sample_weights``); ``cache`` as
    in ``training_set``."""
    from trainer.learn.forest import BlendForest
    samples = training_set(dataset, scenes, max_pixels_per_capture, seed, cache=cache)
    forest = BlendForest(n_trees=5, max_depth=15, random_state=seed).fit(samples.X, samples.y, samples.weight)
    return forest, samples.feature_names


def train_and_save(dataset, out, max_pixels_per_capture=4096, seed=0, metadata=None, on_read=None,
                   on_train=None):
    """Train the blend forest on every scene of the dataset at ``dataset`` and save it to ``out``;
    return the metadata the model file records.

    The one implementation behind ``python -m trainer train``, the service's train job and the
    training-set builder.  The model records what it was trained on: the dataset (``metadata`` may
    name it otherwise), its scenes, algorithms and budgets per scene, the pixels per capture, the
    seed, the feature count, the training time and when; ``metadata`` adds to it.  ``on_read(path)``
    is called before each image is read and ``on_train(scene_count)`` before the fit (the train
    job's progress and cancel points).
    """
    from addon.core.model import save_model
    from trainer.data.dataset import Dataset
    opened = Dataset.open(dataset, on_read=on_read)
    if on_train is not None:
        on_train(len(opened.scenes))
    start = time.perf_counter()
    forest, names = train_forest(opened, opened.scenes, max_pixels_per_capture, seed)
    record = {"dataset": str(dataset), "scenes": opened.scenes, "algorithms": opened.algorithms,
              "budgets": {scene: opened.budgets(scene) for scene in opened.scenes},
              "max_pixels_per_capture": int(max_pixels_per_capture), "seed": int(seed),
              "feature_columns": len(names), "train_s": time.perf_counter() - start,
              "created": time.time(), **(metadata or {})}
    save_model(out, forest.to_model(names, record).compacted())
    return record



def forest_weights(forest, names, capture):
    """Per-pixel weights the forest predicts for a capture, 0.5 where it has no features."""
    columns, valid = capture.features()
    return masked_weights(forest.predict(feature_matrix(columns, names)), valid)

