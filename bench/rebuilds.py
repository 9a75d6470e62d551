"""Issue 17's headline figures as the median and range over independent builds of the sets.

    python -m bench.rebuilds [--builds 3] [--root build] [--quick]
    python -m trainer bench --suite bench.rebuilds

Build 0 is the sets of docs/trainset.md in ``--root``: ``manyscenes`` (``trainset.LARGE_SET``, the
bundled scenes and random seeds 0-59), ``bundled256`` (``trainset.BUNDLED_256``) and ``testset``
(the test split, ``bench.testsplit``), built or resumed.  Build k >= 1 renders every capture of the
three again with other seeds (``trainset.Config.capture_seed`` = k x ``CAPTURE_STRIDE``) into
``<root>/rebuild-<k>/``, and copies build 0's references (``share``): the captures are the draws
that move the figures from build to build (a rebuild of the old set moved the leave-one-out from
8/10 to 6/10), the references are the yardstick and stay.  For each build: a model trained on its
two training sets (``trainset.train_model``), the 256x256 leave-one-out of the bundled scenes
(``bench.loo``'s ``..._256`` figures) and that model on the build's test split (``test_*``).

A build's figures are written to ``<root>/rebuild-<k>/figures.json`` (build 0's too) when it is
done, and a build with that file is not redone; the sets resume as any set does.  Printed: every
build's figures, then per figure ``<name>_median``, ``<name>_min`` and ``<name>_max`` over the
builds, and ``rebuilds`` (how many).  Time measured here: build 0's sets from nothing 56 min (the
three overlapping), each further build's captures about 26 min, and per build about 7 min of
training and 17 min of leave-one-out forests (docs/trainset.md).
"""

import argparse
import dataclasses
import json
import pathlib

import numpy as np

from addon.core.atomic import write_bytes
from bench import loo as bench_loo
from bench import testsplit
from trainer.data import trainset

CAPTURE_STRIDE = 100_000   # far above any set's capture count: no two builds share a capture seed


@dataclasses.dataclass(frozen=True)
class Recipe:
    """What a build is made of: the 32x32 set's and the 256x256 set's settings, the bundled scenes
    (None: every one) and the random training and test seeds."""
    low: trainset.Config = trainset.LARGE_SET
    high: trainset.Config = trainset.BUNDLED_256
    scenes: tuple = None
    random_seeds: tuple = tuple(range(60))
    test_seeds: tuple = tuple(trainset.TEST_SEEDS)


def build_dirs(root, k):
    """(manyscenes, bundled256, testset) of build ``k``."""
    base = pathlib.Path(root) if k == 0 else pathlib.Path(root) / f"rebuild-{k}"
    return base / "manyscenes", base / "bundled256", base / "testset"


def _config(config, k):
    return config if k == 0 else dataclasses.replace(config, capture_seed=k * CAPTURE_STRIDE)


def _built(root, files, config, share, random_seeds=()):
    """The set at ``root``, only opened when it is complete (a resume exports every package again)."""
    names = [*files, *map(trainset.random_name, random_seeds)]
    return (trainset.open_built(root, config, names)
            or trainset.build(root, files, config, share=share, random_seeds=random_seeds))


def run_build(root, k, recipe=Recipe()):
    """Build (or resume) build ``k``'s three sets, train its model and return its figures."""
    many, high, test = build_dirs(root, k)
    share = [[]] * 3 if k == 0 else [[folder] for folder in build_dirs(root, 0)]
    files = trainset.blend_scenes()
    files = {name: files[name] for name in recipe.scenes} if recipe.scenes else files
    low = _built(many, files, _config(recipe.low, k), share[0], recipe.random_seeds)
    high = _built(high, files, _config(recipe.high, k), share[1])
    model = figures_file(root, k).with_name("model.npz")
    model.parent.mkdir(parents=True, exist_ok=True)
    trainset.train_model([low.root, high.root], model)
    result = bench_loo._held_out_at(high, [low], bench_loo.HIGH_SUFFIX)
    return result + testsplit.evaluate(model, test, _config(recipe.low, k), recipe.test_seeds, share=share[2])


def figures_file(root, k):
    return pathlib.Path(root) / f"rebuild-{k}" / "figures.json"


def summary(builds):
    """Per figure name: the median, min and max over the builds' figures (lists of dicts)."""
    values = {}
    for figures in builds:
        for figure in figures:
            values.setdefault(figure["name"], (figure["unit"], []))[1].append(figure["value"])
    result = []
    for name, (unit, seen) in values.items():
        for stat, value in (("median", np.median(seen)), ("min", np.min(seen)), ("max", np.max(seen))):
            result.append({"name": f"{name}_{stat}", "value": float(value), "unit": unit})
    return result + [{"name": "rebuilds", "value": len(builds), "unit": "builds"}]


# ``--quick`` (``python -m trainer bench --quick``): two builds of the quick leave-one-out's three
# scenes at its settings, one random test scene, in ``build/rebuilds-quick``.
QUICK = Recipe(low=bench_loo.QUICK, high=bench_loo.QUICK_HIGH, scenes=bench_loo.QUICK_SCENES, random_seeds=(),
               test_seeds=tuple(trainset.TEST_SEEDS[:1]))


def run(quick=False, builds=None, root=None, recipe=None):
    """A suite of ``python -m trainer bench``: the builds' figures and their median and range."""
    builds = builds or (2 if quick else 3)
    root = pathlib.Path(root or trainset.ROOT / "build" / ("rebuilds-quick" if quick else ""))
    recipe = recipe or (QUICK if quick else Recipe())
    done = []
    for k in range(builds):
        path = figures_file(root, k)
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            write_bytes(path, json.dumps(run_build(root, k, recipe), indent=1).encode("utf-8"))
        done.append(json.loads(path.read_text("utf-8")))
        print(f"== build {k} ==")
        for figure in done[-1]:
            print(json.dumps(figure))
    result = summary(done)
    for figure in result:
        print(json.dumps(figure))
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--builds", type=int, default=3, help="number of builds, the first being the sets in --root")
    parser.add_argument("--root", type=pathlib.Path, help="folder of build 0's sets (default build/, "
                                                            "with --quick build/rebuilds-quick/)")
    parser.add_argument("--quick", action="store_true", help="the quick recipe (3 scenes at 16x16)")
    args = parser.parse_args(argv)
    run(args.quick, args.builds, args.root)


if __name__ == "__main__":
    main()
