"""Issue 6 and 7 figures: leave-one-scene-out on the real training sets of ``blend_files/``, per pair.

A suite of ``python -m trainer bench`` (``run(quick=False, pairs=...) -> list[dict]``): for each
algorithm pair (default ``BENCH_PAIRS``: Cycles + SPPM, the paper's SPPM + BDPT and SPPM +
Metropolis BDPT, and SPPM + LuxCore vertex merging) builds
its training set (or resumes it: ``AUTOBLEND_TRAINSET`` names the default pair's folder, default
``build/trainset``; other pairs use that name + ``-<pair tag>``, e.g. ``build/trainset-sppm_lux_bdpt``;
quick runs use ``build/trainset-quick...`` with three scenes at 16x16), trains one forest per
held-out scene, prints the error table and writes ``results/`` beside the set (trainer/evaluate/report.py's
CSV/JSON/plots, ``weights_<scene>.png``: optimal against predicted weights, and ``skipped.json``:
the scenes the pair's renderers refused, with the reason).

Figures (one ratio per held-out scene: the geometric mean over its budgets of relMSE ratios):
- ``loo_scenes_blend_lt_average``: fraction of scenes where the forest blend beats the average;
- ``loo_scenes_blend_le_worse``: ... where it is no worse than the worse of A, B given the full time;
- ``loo_scenes_blend_lt_better_fulltime``: ... where it beats the better of A, B given the full time
  (budgets with a render at 2T only);
- ``loo_median_blend_over_average``, ``loo_median_blend_over_expected_optimal``: medians over scenes;
- ``train_s``: mean seconds to train one leave-one-out forest.
Every pair gives each figure with its tag appended (``loo_scenes_blend_lt_average_sppm_lux_bdpt``),
plus ``loo_scenes_skipped_<tag>``; the default pair also gives them under the names above.

At 256x256 (issue 12), when both sets exist (they are not built here: ~20 and ~30 min): each bundled
scene held out of the 32x32 set of the bundled and random scenes (``trainset.LARGE_SET``,
``build/manyscenes`` or ``AUTOBLEND_MANYSCENES``) and of the bundled scenes at 256x256
(``trainset.BUNDLED_256``, ``build/bundled256`` or ``AUTOBLEND_BUNDLED256``), the forest trained on
both and evaluated on the held-out scene's 256x256 captures; the same figures with ``_256``
appended (``loo_median_blend_over_expected_optimal_256``, ``train_s_256``), results in
``results/`` of the 256x256 set.  Quick runs stand in the quick set (16x16) and the same three
scenes at 32x32 (``build/trainset-quick-32``, built or resumed) for the two.

The expected-optimal blend (``trainer.evaluate.records.expected_optimal_weights``) is the ceiling of any
per-pixel blend.
"""

import dataclasses
import io
import json
import os
import pathlib
import sys

import numpy as np

from addon.core.atomic import write_bytes
from addon.core.blend import optimal_weights
from trainer.evaluate import loo
from trainer.data import dataset as ds
from trainer.data import trainset
from trainer.evaluate.records import per_scene_ratios
from trainer.evaluate.report import format_table, write_results
from trainer.learn.train import forest_weights
from trainer.algorithms import DEFAULT_PAIR, PAPER_PAIRS, SEPARATOR, parse_pair

QUICK_SCENES = ("cornell_diffuse", "caustic_sphere", "glossy_metals")
QUICK = trainset.Config(resolution=16, budgets=(0.1, 0.2, 0.4), runs=2, reference_time_s=1.0)
MAX_PIXELS = 1024  # per capture: 4096 took ~200 s per forest on the full set here


def leave_one_out(dataset, out_dir, max_pixels=MAX_PIXELS, seed=0, held_out_scenes=None, training_scenes=None,
                  also_train_on=()):
    """(records, seconds per forest): ``trainer.evaluate.loo.leave_one_out`` (of ``held_out_scenes``
    trained on ``training_scenes``, default all, of ``dataset`` and the ``also_train_on`` sets) with a
    weight-map PNG per held-out scene."""
    train_times = []

    def weight_map(held_out, forest, names, train_s):
        train_times.append(train_s)
        capture = dataset.load(held_out, dataset.budgets(held_out)[0], 0)
        _weight_png(pathlib.Path(out_dir) / f"weights_{held_out}.png", capture, forest_weights(forest, names, capture))

    records = loo.leave_one_out(dataset, max_pixels, seed, on_forest=weight_map, held_out_scenes=held_out_scenes,
                                training_scenes=training_scenes, also_train_on=also_train_on)
    return records, float(np.mean(train_times))


def _weight_png(path, capture, predicted):
    """Optimal (left) and predicted (right) weights of one capture, 0 black .. 1 white (A)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    optimal = optimal_weights(capture.reference, capture.rgb_a, capture.rgb_b)
    buffer = io.BytesIO()
    plt.imsave(buffer, np.concatenate([optimal, np.ones((optimal.shape[0], 2)), predicted], axis=1),
               cmap="gray", vmin=0, vmax=1, format="png")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, buffer.getvalue())


def figures(records, train_s=None, prefix="loo"):
    """The figures of error records, named ``<prefix>_...``: ``loo`` for the leave-one-out,
    ``test`` for a final model on the test split (``bench/testsplit.py``); ``train_s`` when given."""
    def fraction(ratios, test):
        return float(np.mean([test(v) for v in ratios.values()])) if ratios else float("nan")

    over_average = per_scene_ratios(records, "forest", "average")
    over_worse = per_scene_ratios(records, "forest", "worse")
    over_better = per_scene_ratios(records, "forest", "better")
    over_expected = per_scene_ratios(records, "forest", "expected_optimal")
    result = [
        {"name": "scenes_blend_lt_average", "value": fraction(over_average, lambda v: v < 1), "unit": "fraction"},
        {"name": "scenes_blend_le_worse", "value": fraction(over_worse, lambda v: v <= 1), "unit": "fraction"},
        {"name": "scenes_blend_lt_better_fulltime", "value": fraction(over_better, lambda v: v < 1),
         "unit": "fraction"},
        {"name": "median_blend_over_average", "value": float(np.median(list(over_average.values()))),
         "unit": "relMSE ratio"},
        {"name": "median_blend_over_expected_optimal", "value": float(np.median(list(over_expected.values()))),
         "unit": "relMSE ratio"},
    ]
    result = [{**figure, "name": f"{prefix}_{figure['name']}"} for figure in result]
    return result + ([{"name": "train_s", "value": train_s, "unit": "s"}] if train_s is not None else [])


def scene_table(records):
    """Per held-out scene: the forest's relMSE over average, worse, better (full time), w*."""
    columns = {"average": per_scene_ratios(records, "forest", "average"),
               "worse": per_scene_ratios(records, "forest", "worse"),
               "better": per_scene_ratios(records, "forest", "better"),
               "expected_optimal": per_scene_ratios(records, "forest", "expected_optimal")}
    lines = ["forest relMSE / ... (geometric mean over budgets)",
             f"{'scene':<18}" + "".join(f"{name:>18}" for name in columns)]
    for scene in sorted(columns["average"]):
        lines.append(f"{scene:<18}" + "".join(f"{columns[n].get(scene, float('nan')):>18.3f}" for n in columns))
    return "\n".join(lines)


def pair_tag(pair):
    """The suffix of a pair's figure names and set folder: ``sppm+lux_bdpt`` -> ``sppm_lux_bdpt``."""
    return parse_pair(pair).name.replace(SEPARATOR, "_")


def dataset_dir(quick, pair=DEFAULT_PAIR.name):
    """The set folder of a pair: ``build/trainset`` (or ``AUTOBLEND_TRAINSET``) for the default
    pair, with ``-quick`` for quick runs, and ``-<pair tag>`` after it for any other pair."""
    default = trainset.ROOT / "build" / ("trainset-quick" if quick else "trainset")
    root = pathlib.Path(os.environ.get("AUTOBLEND_TRAINSET", default))
    return root if parse_pair(pair) == DEFAULT_PAIR else root.with_name(f"{root.name}-{pair_tag(pair)}")


def run_pair(files, root, config, share=()):
    """Build or resume one pair's set in ``root`` (copying what the ``share`` sets already rendered,
    ``trainset.build``), run the leave-one-out and print its tables;
    return its figures: every figure suffixed with the pair's tag, and for the default pair the
    unsuffixed names too, plus ``loo_scenes_skipped_<tag>`` (scenes the pair refused)."""
    tag = pair_tag(config.pair)
    dataset = trainset.build(root, files, config, share=share)
    refused = trainset.skipped(root)
    if len(dataset.scenes) < 2:
        raise trainset.TrainsetError(f"{root}: leave-one-out needs two scenes, {config.pair} has "
                                     f"{dataset.scenes} (skipped: {refused})")
    records, train_s = leave_one_out(dataset, root / "results", MAX_PIXELS)
    write_results(records, root / "results")
    write_bytes(root / "results" / trainset.SKIPPED_FILE, json.dumps(refused, indent=1).encode("utf-8"))
    print(f"== {config.pair} ==")
    print(format_table(records))
    print(scene_table(records))
    own = figures(records, train_s)
    result = own if parse_pair(config.pair) == DEFAULT_PAIR else []
    result += [{**figure, "name": f"{figure['name']}_{tag}"} for figure in own]
    return result + [{"name": f"loo_scenes_skipped_{tag}", "value": len(refused), "unit": "scenes"}]


# The pairs ``make bench`` compares: the project's, the paper's two, and SPPM + vertex merging.
BENCH_PAIRS = (DEFAULT_PAIR.name, *(pair.name for pair in PAPER_PAIRS), "sppm+lux_vcm")


# The quick stand-in of the 256x256 set: the quick set's scenes at twice its resolution.
QUICK_HIGH = dataclasses.replace(QUICK, resolution=2 * QUICK.resolution)
HIGH_SUFFIX = "_256"
CROPS_SUFFIX = "_720crop"


def high_resolution_dirs(quick):
    """(the low-resolution set, the 256x256 set) of the 256x256 leave-one-out (module docstring)."""
    if quick:
        low = dataset_dir(True)
        return low, low.with_name(f"{low.name}-{QUICK_HIGH.resolution}")
    build = trainset.ROOT / "build"
    return (pathlib.Path(os.environ.get("AUTOBLEND_MANYSCENES", build / "manyscenes")),
            pathlib.Path(os.environ.get("AUTOBLEND_BUNDLED256", build / "bundled256")))


def run_high_resolution(quick=False):
    """The 256x256 leave-one-out's figures (``..._256``) and, when the set of 256x256 crops of a
    1280x720 frame exists (``AUTOBLEND_CROPS720``, default ``build/crops720``: trainset.CROPS_720P),
    the same held out at those crops (``..._720crop``, trained on all three sets); none, with a note,
    when a set is missing.  Quick runs build (or resume) their two small sets instead."""
    low_root, high_root = high_resolution_dirs(quick)
    if quick:
        files = {name: trainset.blend_scenes()[name] for name in QUICK_SCENES}
        low, high = trainset.build(low_root, files, QUICK), trainset.build(high_root, files, QUICK_HIGH)
        return _held_out_at(high, [low], HIGH_SUFFIX)
    missing = [str(root) for root in (low_root, high_root) if not (root / ds.INDEX).is_file()]
    if missing:
        print(f"note: no 256x256 leave-one-out: no set in {', '.join(missing)} (docs/trainset.md builds them)",
              file=sys.stderr)
        return []
    low, high = ds.Dataset.open(low_root), ds.Dataset.open(high_root)
    result = _held_out_at(high, [low], HIGH_SUFFIX)
    crops_root = pathlib.Path(os.environ.get("AUTOBLEND_CROPS720", trainset.ROOT / "build" / "crops720"))
    if (crops_root / ds.INDEX).is_file():
        result += _held_out_at(ds.Dataset.open(crops_root), [low, high], CROPS_SUFFIX)
    else:
        print(f"note: no 720p-crop leave-one-out: no set in {crops_root}", file=sys.stderr)
    return result


def _held_out_at(held, others, suffix):
    """Leave-one-out of ``held``'s scenes, each forest trained on the other scenes of ``held`` and
    ``others``; the figures with ``suffix``."""
    records, train_s = leave_one_out(held, held.root / "results", MAX_PIXELS, also_train_on=others)
    write_results(records, held.root / "results")
    print(f"== {held.root.name}: held out of {', '.join(s.root.name for s in [*others, held])} ==")
    print(format_table(records))
    print(scene_table(records))
    return [{**figure, "name": figure["name"] + suffix} for figure in figures(records, train_s)]


def run(quick=False, pairs=BENCH_PAIRS):
    files = trainset.blend_scenes()
    if quick:
        files = {name: files[name] for name in QUICK_SCENES}
    result, built = [], []
    for pair in pairs:
        config = dataclasses.replace(QUICK if quick else trainset.Config(), pair=pair)
        result += run_pair(files, dataset_dir(quick, pair), config, share=built)
        built.append(dataset_dir(quick, pair))   # its references (and shared members) serve the next pairs
    result += run_high_resolution(quick)
    for figure in result:
        print(json.dumps(figure))
    return result
