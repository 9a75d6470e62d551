"""Leave-one-scene-out: one forest per held-out scene, trained on all the others, and the error
records of every method on the held-out scene (``trainer.evaluate.records``)."""

import time

from trainer.data.dataset import DatasetError
from trainer.evaluate.records import scene_errors
from trainer.learn.train import Sets, train_forest
from trainer.progress import progress


def leave_one_out(dataset, max_pixels_per_capture=4096, seed=0, on_forest=None, held_out_scenes=None,
                  training_scenes=None, also_train_on=()):
    """Records of every scene of ``held_out_scenes`` (default: all of ``dataset``), each evaluated on
    ``dataset``'s captures with a forest trained on all the other scenes of ``training_scenes``
    (default: every scene).  A set of bundled and random scenes holds out only the bundled ones,
    each forest still learning from every random scene; ``training_scenes`` = the bundled ones gives
    the same held-out scenes without them.

    ``also_train_on``: more sets (other resolutions, budgets) the forests learn from as well
    (``trainer.learn.train.Sets``, ``dataset`` first); a scene is one scene whatever set holds it,
    so the held-out scene is left out of every set, and ``training_scenes`` defaults to the scenes of
    them all.

    ``on_forest(held_out, forest, names, train_s)``, if given, is called with each forest and the
    seconds it took to train (the bench's weight maps and timings)."""
    sets = Sets([dataset, *also_train_on])
    scenes = sets.scenes
    if len(scenes) < 2:
        raise DatasetError(f"{sets.root}: leave-one-scene-out needs 2+ scenes, found {len(scenes)}")
    unknown = sorted((set(held_out_scenes or ()) - set(dataset.scenes)) | (set(training_scenes or ()) - set(scenes)))
    if unknown:
        raise DatasetError(f"{sets.root}: no scene(s) {', '.join(unknown)} to hold out or train on")
    records, cache = [], {}
    for held_out in progress(held_out_scenes or dataset.scenes, desc="leave-one-scene-out"):
        start = time.perf_counter()
        forest, names = train_forest(sets, [s for s in training_scenes or scenes if s != held_out],
                                     max_pixels_per_capture, seed, cache)
        if on_forest is not None:
            on_forest(held_out, forest, names, time.perf_counter() - start)
        records += scene_errors(dataset, held_out, forest, names)
    return records
