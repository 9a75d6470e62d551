"""The on-disk training dataset (layout in docs/dataset.md): a JSON index, per scene a reference EXR,
per (budget, run) the two algorithms' EXRs; loading with checks, and training samples for the forest.
"""

import dataclasses
import functools
import json
import os
import pathlib
import zlib

import numpy as np

from addon.core.atomic import write_text
from addon.core.blend import optimal_ratio
from addon.core.features import feature_matrix, luminance, path_features, used_columns
from addon.core.paths import CLASS_PREFIX
from trainer.data.exr import ExrError, read_exr, rgb, write_exr

FORMAT = "autoblend-dataset"
VERSION = 1
INDEX = "index.json"
ALGORITHMS = ("a", "b")
# The relMSE denominator's epsilon, I^2 + 1e-2 (trainer/evaluate/records.py reports with it).
RELMSE_EPSILON = 1e-2
# Fewest mean share of a class over the training samples for it to become a feature column.
MIN_CLASS_SHARE = 1e-4


class DatasetError(ValueError):
    """A dataset that cannot be used as asked; the message names the file or entry."""


def render_path(scene, budget, run, algorithm):
    """Relative path of one render, e.g. ``cornell/budget_2/run_0/a.exr``."""
    return f"{scene}/budget_{budget:g}/run_{run}/{algorithm}.exr"


@dataclasses.dataclass(frozen=True)
class Capture:
    """One (scene, budget, run): the reference and both renders, all the same resolution."""

    scene: str
    budget: float
    run: int
    reference: np.ndarray   # (H, W, 3) float32
    a: object               # trainer.data.exr.ExrImage
    b: object

    # Stacked once per capture: the weights, sample weights, blends and errors all read them.
    @functools.cached_property
    def rgb_a(self):
        return rgb(self.a)

    @functools.cached_property
    def rgb_b(self):
        return rgb(self.b)

    def features(self):
        """(columns, valid) of this capture: features from both renders' contributions summed."""
        return path_features(self.a.channels, self.b.channels)


class Dataset:
    """A dataset opened from its ``index.json``; images are read when asked for.

    ``on_read(path)``, when given, is called before every image is read: the service's train job
    reports progress there, which is where its cancel takes effect (trainer/service/runner.py).
    """

    def __init__(self, root, index, on_read=None):
        self.root = pathlib.Path(root)
        self.algorithms = index["algorithms"]
        self._scenes = index["scenes"]
        self._references = {}
        self._on_read = on_read

    @classmethod
    def open(cls, root, on_read=None):
        path = pathlib.Path(root) / INDEX
        try:
            index = json.loads(path.read_text())
        except FileNotFoundError:
            raise DatasetError(f"{path}: no dataset index") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise DatasetError(f"{path}: not valid JSON ({err})") from None
        except RecursionError:
            raise DatasetError(f"{path}: not valid JSON (nested too deeply)") from None
        _check_index(path, index)
        return cls(root, index, on_read)

    @property
    def scenes(self):
        return sorted(self._scenes)

    def budgets(self, scene):
        return sorted({r["budget"] for r in self._entry(scene)["renders"]})

    def runs(self, scene, budget):
        return sorted(r["run"] for r in self._entry(scene)["renders"] if r["budget"] == budget)

    def reference(self, scene):
        if scene not in self._references:
            image = self._read(self._entry(scene)["reference"], require_time=False)
            self._references[scene] = (rgb(image), image.size)
        return self._references[scene][0]

    def load(self, scene, budget, run):
        """The capture of one (scene, budget, run), every file checked against the reference."""
        matches = [r for r in self._entry(scene)["renders"] if r["budget"] == budget and r["run"] == run]
        if not matches:
            raise DatasetError(f"{self.root / INDEX}: scene {scene!r} has no render at budget {budget:g}, run {run}")
        reference = self.reference(scene)
        size = self._references[scene][1]
        images = {}
        for algorithm in ALGORITHMS:
            images[algorithm] = self._read(matches[0][algorithm], require_time=True)
            if images[algorithm].size != size:
                raise DatasetError(f"{self.root / matches[0][algorithm]}: {images[algorithm].size[0]}x"
                                   f"{images[algorithm].size[1]} but the reference is {size[0]}x{size[1]}")
        return Capture(scene, budget, run, reference, images["a"], images["b"])

    def captures(self, scenes=None):
        """Every capture of the given scenes (default all), in (scene, budget, run) order."""
        for scene in scenes if scenes is not None else self.scenes:
            for budget in self.budgets(scene):
                for run in self.runs(scene, budget):
                    yield self.load(scene, budget, run)

    def _entry(self, scene):
        if scene not in self._scenes:
            raise DatasetError(f"{self.root / INDEX}: no scene {scene!r}; scenes: {', '.join(self.scenes)}")
        return self._scenes[scene]

    def _read(self, relative, require_time):
        path = self.root / relative
        if self._on_read is not None:
            self._on_read(path)
        # The index is data: no entry may lead out of the dataset, through a symlink either (the
        # service serves datasets of its work directory and must not read files elsewhere).
        root = os.path.realpath(self.root)
        if os.path.commonpath([root, os.path.realpath(path)]) != root:
            raise DatasetError(f"{path}: resolves to {os.path.realpath(path)}, outside the dataset {root}")
        try:
            image = read_exr(path)
        except ExrError as err:
            raise DatasetError(str(err)) from None
        missing = [c for c in "RGB" if c not in image.channels]
        if missing:
            raise DatasetError(f"{path}: missing channel(s) {', '.join(missing)}")
        if require_time and not isinstance(image.header.get("render_time"), (int, float)):
            raise DatasetError(f"{path}: header has no numeric 'render_time'")
        return image


def _check_index(path, index):
    if not isinstance(index, dict) or index.get("format") != FORMAT or index.get("version") != VERSION:
        raise DatasetError(f"{path}: not an {FORMAT} version {VERSION} index")
    for key in ("algorithms", "scenes"):
        if not isinstance(index.get(key), dict):
            raise DatasetError(f"{path}: '{key}' must be an object")
    for scene, entry in index["scenes"].items():
        if not isinstance(entry, dict) or not isinstance(entry.get("reference"), str):
            raise DatasetError(f"{path}: scene {scene!r} needs a 'reference' path")
        _check_relative(path, scene, entry["reference"])
        renders = entry.get("renders", [])
        if not isinstance(renders, list) or not all(isinstance(render, dict) for render in renders):
            raise DatasetError(f"{path}: scene {scene!r}: 'renders' must be a list of objects")
        for render in renders:
            if not (isinstance(render.get("budget"), (int, float)) and isinstance(render.get("run"), int)):
                raise DatasetError(f"{path}: scene {scene!r} has a render without numeric budget and run")
            for algorithm in ALGORITHMS:
                _check_relative(path, scene, render.get(algorithm))


def _check_relative(path, scene, relative):
    if not isinstance(relative, str) or pathlib.PurePosixPath(relative).is_absolute() or ".." in relative.split("/"):
        raise DatasetError(f"{path}: scene {scene!r}: {relative!r} must be a relative path inside the dataset")


class DatasetWriter:
    """Writes EXRs in the dataset layout and, on ``finish``, the index (atomically)."""

    def __init__(self, root, algorithms):
        self.root = pathlib.Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.index = {"format": FORMAT, "version": VERSION, "algorithms": dict(algorithms), "scenes": {}}

    def add_reference(self, scene, channels, header=None):
        relative = f"{scene}/reference.exr"
        self._write(relative, channels, header)
        self.index["scenes"][scene] = {"reference": relative, "renders": []}

    def add_render(self, scene, budget, run, renders):
        """``renders`` maps "a" and "b" to (channels, header); the header must hold render_time."""
        entry = {"budget": float(budget), "run": int(run)}
        for algorithm in ALGORITHMS:
            channels, header = renders[algorithm]
            entry[algorithm] = render_path(scene, budget, run, algorithm)
            self._write(entry[algorithm], channels, header)
        self.index["scenes"][scene]["renders"].append(entry)

    def finish(self):
        write_json(self.root / INDEX, self.index)
        return Dataset.open(self.root)

    def _write(self, relative, channels, header):
        path = self.root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        write_exr(path, channels, header)


def write_json(path, data):
    """Write JSON atomically (`addon.core.atomic`)."""
    write_text(path, json.dumps(data, indent=1, sort_keys=True))


@dataclasses.dataclass
class TrainingSet:
    """Feature matrix, target weights (the unclamped optimal weight of each sample, float64),
    per-sample weights and the column names (the model's order)."""

    X: np.ndarray
    y: np.ndarray
    feature_names: list
    weight: np.ndarray


def sample_weights(I, Ia, Ib):
    """Per-pixel training weight ``(Ya - Yb)^2 / (Y^2 + RELMSE_EPSILON)`` on luminance, float64.

    A blend with weight w has the squared error ``(Ya - Yb)^2 (w - w_unclamped)^2`` at a pixel; divided
    like the reported relMSE, this weighs each sample by what a wrong w costs there (see
    ``trainer/learn/forest.py``).  Overflow (|Ya - Yb| beyond ~1e154) gives inf.
    """
    y, ya, yb = (luminance(x) for x in (I, Ia, Ib))
    with np.errstate(over="ignore", invalid="ignore"):
        return ((ya - yb) / np.sqrt(y * y + RELMSE_EPSILON)) ** 2


def training_set(dataset, scenes=None, max_pixels_per_capture=4096, seed=0, min_class_share=MIN_CLASS_SHARE,
                 cache=None):
    """Samples from every capture of ``scenes``: valid pixels with a defined w_opt and a finite
    sample weight, at most ``max_pixels_per_capture`` from each (uniformly at random, drawn per
    capture from ``seed`` and its scene, budget and run, so a capture gives the same samples in
    every set it is part of) so training stays fast.  ``cache`` (a dict) keeps each scene's samples
    for the next call: leave-one-out trains ten forests on overlapping scenes.

    Columns: every non-class column used somewhere (groups, aggregates, pair contrast), and the
    ``class.*`` columns whose mean share over the samples is at least ``min_class_share``: a class
    that rare cannot be learned from and only slows the fit; its energy still counts in the
    ``agg.*`` columns.
    """
    cache = {} if cache is None else cache
    picked = []
    for scene in dataset.scenes if scenes is None else scenes:
        key = (scene, max_pixels_per_capture, seed)
        if key not in cache:
            cache[key] = [_capture_samples(c, max_pixels_per_capture, seed) for c in dataset.captures([scene])]
        picked += cache[key]
    if not picked:
        raise DatasetError(f"{dataset.root / INDEX}: no captures in scenes {scenes}")
    names = _training_columns([cols for cols, _, _ in picked], min_class_share)
    if not names:
        raise DatasetError(f"{dataset.root / INDEX}: no pixel carries any class or group contribution")
    X = np.concatenate([feature_matrix(cols, names) for cols, _, _ in picked])
    y = np.concatenate([w for _, w, _ in picked])   # float64: an unclamped ratio can pass 1e38
    weight = np.concatenate([weight for _, _, weight in picked])
    return TrainingSet(X, y, names, weight)


def _capture_samples(capture, max_pixels, seed):
    """(columns, unclamped optimal weight, sample weight) of the usable pixels drawn from one capture:
    the exact leaf target of ``trainer/learn/forest.py``, finite wherever A and B differ."""
    columns, valid = capture.features()
    w = optimal_ratio(capture.reference, capture.rgb_a, capture.rgb_b)
    weight = sample_weights(capture.reference, capture.rgb_a, capture.rgb_b)
    usable = valid & np.isfinite(w) & np.isfinite(weight)
    keep = np.flatnonzero(usable.ravel())
    if keep.size > max_pixels:
        name = f"{capture.scene}/{capture.budget!r}/{capture.run}".encode("utf-8")
        rng = np.random.default_rng([seed, zlib.crc32(name)])
        keep = np.sort(rng.choice(keep, max_pixels, replace=False))
    return {name: col.ravel()[keep] for name, col in columns.items()}, w.ravel()[keep], weight.ravel()[keep]


def _training_columns(picked_columns, min_class_share):
    """Sorted used column names, rare classes dropped (see ``training_set``)."""
    totals, n = {}, sum(len(next(iter(cols.values()))) for cols in picked_columns)
    for cols in picked_columns:
        for name, values in cols.items():
            totals[name] = totals.get(name, 0.0) + float(np.sum(values, dtype=np.float64))
    used = set().union(*(used_columns(cols) for cols in picked_columns))
    return sorted(name for name in used
                  if not name.startswith(CLASS_PREFIX) or n and totals[name] / n >= min_class_share)
