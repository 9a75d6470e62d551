"""Issue 17 figures on the untouched test split: one final model on the 20 reserved random scenes.

    python -m bench.testsplit [--model M.npz] [--testset DIR] [--quick]
    python -m trainer bench --suite bench.testsplit      # AUTOBLEND_MODEL, AUTOBLEND_TESTSET

A suite of ``python -m trainer bench`` (``run(quick=False) -> list[dict]``).  Builds (or resumes) the
set of the random scenes of ``trainset.TEST_SEEDS`` (1000-1019; ``random_scene.training_scene``) at
``trainset.LARGE_SET``'s settings in ``build/testset`` (``AUTOBLEND_TESTSET``), then evaluates the one
model file ``AUTOBLEND_MODEL`` (default ``addon/models/default.npz``) on it; a set that holds every
test scene already is only opened (``trainset.open_built``), not resumed.  No forest is trained
and nothing is tuned here: the split only ever sees a final model (README, "Which choices were made
on which split").  Quick runs: the first 3 test seeds at ``bench.loo.QUICK``'s settings in
``build/testset-quick``.

Figures, with the leave-one-out's definitions (``bench.loo.figures``, prefix ``test``; one ratio per
scene, the geometric mean over its budgets of relMSE ratios):
``test_scenes_blend_lt_average``, ``test_scenes_blend_le_worse``,
``test_scenes_blend_lt_better_fulltime``, ``test_median_blend_over_average``,
``test_median_blend_over_expected_optimal``, and ``test_scenes`` (scenes evaluated).
The error records, plots and a per-scene table go to ``results/`` beside the set.
"""

import argparse
import json
import os
import pathlib

from bench import loo as bench_loo
from trainer.data import trainset
from trainer.evaluate.final import model_errors
from trainer.evaluate.report import format_table, write_results

DEFAULT_MODEL = trainset.ROOT / "addon" / "models" / "default.npz"
QUICK_SEEDS = 3


def testset_dir(quick):
    default = trainset.ROOT / "build" / ("testset-quick" if quick else "testset")
    return pathlib.Path(os.environ.get("AUTOBLEND_TESTSET", default))


def evaluate(model, root, config, seeds=trainset.TEST_SEEDS, share=()):
    """Build or resume the test split's set in ``root`` (only opened when it holds every scene already:
    ``trainset.open_built``; copying what the ``share`` sets rendered) and return the figures of
    ``model`` on it; prints the error and per-scene tables, writes ``results/``."""
    dataset = (trainset.open_built(root, config, map(trainset.random_name, seeds))
               or trainset.build(root, {}, config, share=share, random_seeds=seeds))
    records = model_errors(dataset, model)
    write_results(records, root / "results")
    print(f"== test split: {model} on {len(dataset.scenes)} scenes ({root}) ==")
    print(format_table(records))
    print(bench_loo.scene_table(records))
    return bench_loo.figures(records, prefix="test") + [
        {"name": "test_scenes", "value": len(dataset.scenes), "unit": "scenes"}]


def run(quick=False, model=None, root=None):
    model = pathlib.Path(model or os.environ.get("AUTOBLEND_MODEL", DEFAULT_MODEL))
    seeds = trainset.TEST_SEEDS[:QUICK_SEEDS] if quick else trainset.TEST_SEEDS
    result = evaluate(model, pathlib.Path(root or testset_dir(quick)),
                      bench_loo.QUICK if quick else trainset.LARGE_SET, seeds)
    for figure in result:
        print(json.dumps(figure))
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=pathlib.Path, help=f"model file (default {DEFAULT_MODEL})")
    parser.add_argument("--testset", type=pathlib.Path, help="the test split's set folder (built or resumed)")
    parser.add_argument("--quick", action="store_true", help="3 test scenes at 16x16")
    args = parser.parse_args(argv)
    run(args.quick, args.model, args.testset)


if __name__ == "__main__":
    main()
