"""Assemble a scene of a dataset: its plan of renders, the one render-or-copy loop, its index entry.

The service's dataset job and the training-set builder both add scenes this way.  A plan lists
every file of a scene, reference first; every render gets its own seed so that runs are
independent and A and B never share noise.  A file that is already the render the plan asks for
(same algorithm, budget, seed and ``algorithm_version``) is kept, so an interrupted build resumes.
The scene's index entry is written by the caller once all its files exist.
"""

import dataclasses
import json

import numpy as np

from trainer.data import dataset as ds


@dataclasses.dataclass(frozen=True)
class PlanStep:
    """One file of a scene: its path in the dataset, the algorithm and budget that render it, its
    seed, and which image it is ("reference", "a" or "b")."""
    relative: str
    algorithm: str
    time_s: float
    seed: int
    key: str


def plan(scene, algorithms, budgets, runs, reference_time_s, reference_algorithm, seed, capture_seed=None):
    """The ``PlanStep`` of every file of ``scene``, reference first (seed ``seed``), then the captures
    of seeds ``capture_seed``, ``capture_seed`` + 1, ... (default ``seed`` + 1); ``algorithms`` maps "a", "b"."""
    first = seed + 1 if capture_seed is None else capture_seed
    steps = [PlanStep(f"{scene}/reference.exr", reference_algorithm, reference_time_s, seed, "reference")]
    for budget in budgets:
        for run in range(runs):
            for key in ("a", "b"):
                steps.append(PlanStep(ds.render_path(scene, budget, run, key), algorithms[key], budget,
                                      first + len(steps) - 1, key))
    return steps


def complete_render(path, step):
    """Whether ``path`` is already the render ``step`` asks for: same algorithm, budget and seed,
    and for the trainer's own algorithms the same ``algorithm_version`` (``trainer/algorithms.py``)."""
    from trainer.algorithms import algorithm_version
    from trainer.data.exr import ExrError, read_exr
    if not path.is_file():
        return False
    try:
        header = read_exr(path).header
    except ExrError:
        return False
    # EXR float attributes are 32-bit: compare the budget at that precision.
    version = algorithm_version(step.algorithm)
    return (header.get("algorithm") == step.algorithm and header.get("seed") == step.seed
            and np.float32(header.get("budget_s", np.nan)) == np.float32(step.time_s)
            and (version is None or header.get("algorithm_version") == version))


def assemble(steps, out_path, render, source=lambda step: None, copy=None, on_step=None):
    """Make every step's file: copy it where ``source(step)`` gives a file, keep it where it is
    complete already, else ``render(step, out, start, end)`` (``start..end``: the share of the
    steps' seconds before and after it, for progress).  ``out_path(step)`` makes the file's folder and
    says where it goes (the service confines it to its work directory), ``copy(source, out, step)`` copies, and
    ``on_step(step, start)`` is called first for each.  Returns the relative paths rendered,
    copied and skipped."""
    total, done = sum(step.time_s for step in steps) or 1.0, 0.0
    result = {"rendered": [], "copied": [], "skipped": []}
    for step in steps:
        if on_step is not None:
            on_step(step, done / total)
        out = out_path(step)
        origin = source(step)
        if origin is not None:
            copy(origin, out, step)
            result["copied"].append(step.relative)
        elif complete_render(out, step):
            result["skipped"].append(step.relative)
        else:
            render(step, out, done / total, (done + step.time_s) / total)
            result["rendered"].append(step.relative)
        done += step.time_s
    return result


def scene_entry(scene, budgets, runs, reference):
    """A scene's entry in the dataset index: its reference and its render pairs."""
    return {"reference": reference, "renders": [
        {"budget": float(budget), "run": run, **{key: ds.render_path(scene, budget, run, key) for key in "ab"}}
        for budget in budgets for run in range(runs)]}


def open_index(root, algorithms, error=ValueError, **extra):
    """The dataset's index (a new one if there is none, with ``extra`` fields); its algorithm pair
    must be ``algorithms`` or ``error`` is raised."""
    if not (root / ds.INDEX).exists():
        return {"format": ds.FORMAT, "version": ds.VERSION, "algorithms": algorithms, **extra, "scenes": {}}
    ds.Dataset.open(root)
    index = json.loads((root / ds.INDEX).read_text(encoding="utf-8"))
    if index["algorithms"] != algorithms:
        raise error(f"{root / ds.INDEX}: the dataset holds algorithms {index['algorithms']}, "
                    f"not {algorithms}; use another dataset directory")
    return {**index, **extra}
