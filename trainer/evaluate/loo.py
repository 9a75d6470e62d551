"""Leave-one-scene-out: one forest per held-out scene, trained on all the others, and the error
records of every method on the held-out scene (``trainer.evaluate.records``)."""

import time

from trainer.data.dataset import DatasetError
from trainer.evaluate.records import scene_errors
from trainer.learn.train import train_forest
from trainer.progress import progress


def leave_one_out(dataset, max_pixels_per_capture=4096, seed=0, on_forest=None, held_out_scenes=None,
                  training_scenes=None):
    """Records of every scene of ``held_out_scenes`` (default: all), each evaluated with a forest
    trained on all the other scenes of ``training_scenes`` (default: the whole set).  A set of bundled
    and random scenes holds out only the bundled ones, each forest still learning from every random
    scene; ``training_scenes`` = the bundled ones gives the same held-out scenes without them.

    ``on_forest(held_out, forest, names, train_s)``, if given, is called with each forest and the
    seconds it took to train (the bench's weight maps and timings)."""
    scenes = dataset.scenes
    if len(scenes) < 2:
        raise DatasetError(f"{dataset.root}: leave-one-scene-out needs 2+ scenes, found {len(scenes)}")
    unknown = sorted((set(held_out_scenes or ()) | set(training_scenes or ())) - set(scenes))
    if unknown:
        raise DatasetError(f"{dataset.root}: no scene(s) {', '.join(unknown)} to hold out or train on")
    records, cache = [], {}
    for held_out in progress(held_out_scenes or scenes, desc="leave-one-scene-out"):
        start = time.perf_counter()
        forest, names = train_forest(dataset, [s for s in training_scenes or scenes if s != held_out],
                                     max_pixels_per_capture, seed, cache)
        if on_forest is not None:
            on_forest(held_out, forest, names, time.perf_counter() - start)
        records += scene_errors(dataset, held_out, forest, names)
    return records

