"""``python -m trainer``: one argparse parser with a subcommand per job of the training service.

Each subcommand is a table row (name, handler, help, options); ``build_parser`` turns the table
into the parser, so every option has its help text in one place.  Heavy modules are imported inside
the handlers so that ``--help`` and unrelated subcommands stay fast.

Errors: a user error (a bad option value, a missing or unreadable input, an output that would
overwrite an input) is one line on stderr and exit code 2, found before any long work starts; a
traceback appears only for a bug, followed by a line asking to report it (exit code 1).
"""

import argparse
import math
import pathlib
import sys
import tempfile
import traceback


from trainer.algorithms import names
from trainer.service.params import MAX_TIME_S, SEED_LIMIT  # the service's limits hold on the command line too

DEFAULT_MAX_PIXELS = 4096
BLEND_FILES = pathlib.Path(__file__).resolve().parent.parent / "blend_files"
EXIT_USAGE, EXIT_BUG, EXIT_INTERRUPTED = 2, 1, 130
BUG_LINE = ("This is a bug in Auto-blend, not a problem with the input: please report it with the "
            "traceback above and the command line.")


class UsageError(ValueError):
    """A user error the command line found itself (an option value, an output folder...)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse with its error on one line (no usage block): ``prog: error: message``, exit 2."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def bounded(kind, low, high, what):
    """An argparse type: ``kind(text)`` within [low, high] (finite), else a one-line error."""
    def convert(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        return value
    convert.__name__ = what  # argparse names the type in some messages
    return convert


SECONDS = bounded(float, 1e-3, MAX_TIME_S, f"a number of seconds in [0.001, {MAX_TIME_S:g}]")
SEED = bounded(int, 0, SEED_LIMIT - 1, "a seed in [0, 2^31)")


def positive(limit):
    return bounded(int, 1, limit, f"an integer in [1, {limit}]")


def seed_ranges(text):
    """An argparse type: ``0-59`` or ``0-9,20,30-35`` -> the sorted seeds it names."""
    seeds = set()
    for part in text.split(","):
        low, _, high = part.partition("-")
        first, last = SEED(low.strip()), SEED((high or low).strip())
        if last < first:
            raise argparse.ArgumentTypeError(f"{part!r}: a range runs from low to high, e.g. 0-59")
        seeds.update(range(first, last + 1))
    return sorted(seeds)


def check_output_file(option, path):
    """An output file's folder must exist and the path must not be a folder: checked before work."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise UsageError(f"{option} {path} is a directory, not a file")
    if not path.parent.is_dir():
        raise UsageError(f"{option} {path}: the folder {path.parent} does not exist")


def _train(args):
    from trainer.learn.train import train_and_save
    check_output_file("--out", args.out)
    record = train_and_save(args.dataset, args.out, args.max_pixels, args.seed)
    print(f"trained on {len(record['scenes'])} scene(s), {record['feature_columns']} feature columns -> {args.out}")


def _blend(args):
    from addon.core.atomic import check_outputs
    from trainer.learn.apply import blend_files
    outputs = {"--out": args.out, "--weights": args.weights}
    for option, path in outputs.items():
        if path is not None:
            check_output_file(option, path)
    check_outputs({"--a": args.a, "--b": args.b, "--model": args.model}, outputs)
    check_outputs({"--out": args.out}, {"--weights": args.weights})
    try:
        w, valid = blend_files(args.a, args.b, args.model, args.out, args.weights)
    except ValueError as err:   # sizes, channels, a contribution lacking a component
        raise UsageError(str(err)) from None
    print(f"blended {w.shape[1]}x{w.shape[0]}: mean weight of A {float(w.mean()):.3f}, "
          f"{int((~valid).sum())} pixel(s) without features got 0.5 -> {args.out}")


def _evaluate(args):
    from trainer.data.dataset import Dataset
    from trainer.evaluate.loo import leave_one_out
    from trainer.evaluate.report import format_table, write_results
    records = leave_one_out(Dataset.open(args.dataset), args.max_pixels, args.seed)
    write_results(records, args.out)
    print(format_table(records))
    print(f"results in {args.out}")


def _plot(args):
    import json
    from trainer.evaluate.report import plot_error_against_time
    try:
        records = json.loads(args.records.read_text())["records"]
    except (ValueError, KeyError, TypeError) as err:
        raise UsageError(f"{args.records}: not an errors.json of 'evaluate' ({type(err).__name__}: {err})") from None
    if args.scenes:
        missing = sorted(set(args.scenes) - {r["scene"] for r in records})
        if missing:
            raise UsageError(f"{args.records}: no records of scene(s) {', '.join(missing)}")
        records = [r for r in records if r["scene"] in args.scenes]
    check_output_file("--out", args.out)
    plot_error_against_time(records, args.out, title=args.title)
    print(f"wrote {args.out}")


def _synth(args):
    from trainer.data.synthetic import SyntheticConfig, make_dataset
    config = SyntheticConfig(n_scenes=args.scenes, size=args.size, runs=args.runs, seed=args.seed)
    dataset = make_dataset(args.out, config)
    print(f"wrote {len(dataset.scenes)} synthetic scene(s) to {args.out}")


def _demo(args):
    from trainer.evaluate.loo import leave_one_out
    from trainer.evaluate.report import format_table, write_results
    from trainer.data.synthetic import SyntheticConfig, make_dataset
    with tempfile.TemporaryDirectory(prefix="autoblend-demo-") as scratch:
        out = pathlib.Path(args.out) if args.out else pathlib.Path(scratch)
        print(f"1/3 synthetic dataset ({args.scenes} scenes) in {out / 'dataset'}", flush=True)
        dataset = make_dataset(out / "dataset", SyntheticConfig(n_scenes=args.scenes, seed=args.seed))
        print("2/3 leave-one-scene-out: one forest per held-out scene", flush=True)
        records = leave_one_out(dataset, args.max_pixels, args.seed)
        print("3/3 errors\n" + format_table(records))
        if args.out:
            write_results(records, out / "results")
            print(f"CSV, JSON and plots in {out / 'results'}")


def _bench(args):
    from bench.suites import main
    main(json_lines=args.json, quick=args.quick, suites=args.suite)


def _trainset(args):
    from trainer.data.trainset import Config, build_from_folder
    given = {"resolution": args.resolution, "budgets": args.budgets, "runs": args.runs,
             "reference_time_s": args.reference_time, "max_path_length": args.max_path_length,
             "seed": args.seed, "capture_seed": args.capture_seed, "pair": args.pair, "frame": args.frame}
    try:
        config = Config(**{name: value for name, value in given.items() if value is not None})
    except ValueError as err:
        raise UsageError(str(err)) from None
    build_from_folder(args.out, args.blend_files, args.scenes, config, args.scheduler, args.share, args.model,
                      args.random_seeds)


def _render(args):
    from addon.core.atomic import check_outputs
    from addon.core.scene_package import load_package
    from trainer.render.dispatch import render_cli
    check_output_file("--out", args.out)
    check_outputs({"--scene": args.scene}, {"--out": args.out})
    load_package(args.scene)  # a bad package is refused before the renderer starts
    return render_cli(args)


_MAX_PIXELS = (("--max-pixels",), dict(type=positive(2 ** 27), default=DEFAULT_MAX_PIXELS,
                                        help="training pixels sampled per capture (speed cap)"))
_SEED = (("--seed",), dict(type=SEED, default=0, help="random seed, in [0, 2^31)"))
_DATASET = (("--dataset",), dict(required=True, type=pathlib.Path, help="dataset folder (with index.json)"))

COMMANDS = [
    ("train", _train, "train a blend forest on every scene of a dataset", [
        _DATASET,
        (("--out",), dict(required=True, type=pathlib.Path, help="model file to write (.npz)")),
        _MAX_PIXELS, _SEED]),
    ("blend", _blend, "blend two renders with a trained model", [
        (("--a",), dict(required=True, type=pathlib.Path, help="EXR of algorithm A (weight 1 = all A)")),
        (("--b",), dict(required=True, type=pathlib.Path, help="EXR of algorithm B")),
        (("--model",), dict(required=True, type=pathlib.Path, help="model file from 'train'")),
        (("--out",), dict(required=True, type=pathlib.Path, help="blended EXR to write")),
        (("--weights",), dict(type=pathlib.Path, help="also write the weight map to this EXR"))]),
    ("evaluate", _evaluate, "leave-one-scene-out errors of every blending method", [
        _DATASET,
        (("--out",), dict(required=True, type=pathlib.Path, help="folder for errors.csv/json/png")),
        _MAX_PIXELS, _SEED]),
    ("plot", _plot, "relMSE against total render time of A, B, their average and the blend (errors.json)", [
        (("--records",), dict(required=True, type=pathlib.Path, help="errors.json written by 'evaluate' or the bench")),
        (("--out",), dict(required=True, type=pathlib.Path, help="PNG to write")),
        (("--scenes",), dict(nargs="*", help="only these scenes (default: all)")),
        (("--title",), dict(help="a line above the panels"))]),
    ("synth", _synth, "write a synthetic dataset", [
        (("--out",), dict(required=True, type=pathlib.Path, help="dataset folder to create")),
        (("--scenes",), dict(type=positive(1000), default=6, help="number of scenes")),
        (("--size",), dict(type=positive(4096), default=32, help="image width and height in pixels")),
        (("--runs",), dict(type=positive(1000), default=2, help="independent runs per budget")),
        _SEED]),
    ("demo", _demo, "synthetic end to end: dataset, leave-one-scene-out, error table", [
        (("--out",), dict(type=pathlib.Path, help="keep dataset and results here (default: a temp folder)")),
        (("--scenes",), dict(type=positive(1000), default=6, help="number of synthetic scenes")),
        _MAX_PIXELS, _SEED]),
    ("bench", _bench, "print the benchmark figures", [
        (("--json",), dict(action="store_true", help="one JSON object per line: name, value, unit")),
        (("--quick",), dict(action="store_true", help="smaller workloads (for tests)")),
        (("--suite",), dict(action="append", metavar="MODULE",
                            help="run only this suite module (repeatable; default: every suite)"))]),
    ("trainset", _trainset, "build (or resume) the training set of the .blend scenes, then train a model", [
        (("--out",), dict(required=True, type=pathlib.Path, help="dataset folder (created or resumed)")),
        (("--blend-files",), dict(type=pathlib.Path, default=BLEND_FILES, help="folder of .blend scenes")),
        (("--scenes",), dict(nargs="*", help="scene names (default: every .blend in the folder)")),
        (("--random-seeds",), dict(type=seed_ranges, default=[], metavar="SEEDS",
                                   help="also the random scenes of these seeds, e.g. 0-59 or 0-9,20 "
                                        "(1000-1019 are the test split, refused)")),
        # Unset options take trainer.data.trainset.Config's defaults.
        (("--resolution",), dict(type=positive(1 << 13), help="image width and height in pixels")),
        (("--frame",), dict(type=positive(1 << 14), nargs=2, metavar=("W", "H"),
                            help="capture the centred --resolution square of a W x H frame, each render with "
                                 "the work the whole frame gets in its budget (docs/trainset.md, crops)")),
        (("--budgets",), dict(type=SECONDS, nargs="+", help="render time budgets in seconds")),
        (("--runs",), dict(type=positive(1000), help="independent runs per budget")),
        (("--reference-time",), dict(type=SECONDS, help="seconds of each reference render")),
        (("--max-path-length",), dict(type=positive(24), help="longest path in segments")),
        (("--seed",), dict(type=SEED, help="base seed, in [0, 2^31)")),
        (("--capture-seed",), dict(type=SEED, help="seed of the first capture (default: the base seed + 1): "
                                                    "a rebuild with other captures, the same references")),
        (("--pair",), dict(help="algorithms A+B (trainer/algorithms.py), e.g. sppm+lux_bdpt")),
        (("--model",), dict(type=pathlib.Path, help="then train on the whole set and write this model")),
        (("--share",), dict(type=pathlib.Path, nargs="*", default=[],
                            help="other sets to copy identical renders from (references, a shared member)")),
        (("--scheduler",), dict(help="address of a Dask scheduler (default: a local one-worker cluster)"))]),
    ("render", _render, "render a scene package with Mitsuba 3 or LuxCore for a time budget", [
        (("--scene",), dict(required=True, type=pathlib.Path, help="scene package folder (scene.json)")),
        (("--algorithm",), dict(required=True, choices=names("mitsuba") + names("luxcore"),
                                       help="rendering algorithm (lux_*: LuxCore)")),
        (("--time",), dict(required=True, type=SECONDS, help=f"time budget in seconds, at most {MAX_TIME_S:g}")),
        (("--seed",), dict(type=SEED, default=0, help="seed of the first pass, in [0, 2^31)")),
        (("--out",), dict(required=True, type=pathlib.Path, help="EXR file to write (not inside --scene)")),
        (("--spp-per-pass",), dict(type=positive(1 << 16), default=4,
                                   help="samples per pixel of each short pass"))]),
]


def build_parser():
    """The one parser of ``python -m trainer``."""
    parser = OneLineParser(prog="python -m trainer", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, handler, help_text, options in COMMANDS:
        sub = commands.add_parser(name, help=help_text, description=help_text)
        for flags, kwargs in options:
            sub.add_argument(*flags, **kwargs)
        sub.set_defaults(handler=handler)
    from trainer.service.server import add_serve_parser  # the service's options live beside its settings table
    add_serve_parser(commands)
    return parser


def user_errors():
    """The exception types that mean bad input, not a bug: one line and exit code 2."""
    from addon.core.atomic import AliasError
    from addon.core.model import ModelFileError
    from addon.core.scene_package import ScenePackageError
    from trainer.data.dataset import DatasetError
    from trainer.data.exr import ExrError
    from trainer.data.trainset import TrainsetError
    return (UsageError, AliasError, DatasetError, ExrError, ModelFileError, ScenePackageError, TrainsetError, OSError)


def run_guarded(function, *args, expected=()):
    """``function(*args)`` with the command line's error rules; returns the exit code.

    ``expected``: further exception types of this program whose message is the whole story."""
    try:
        return function(*args) or 0
    except (*user_errors(), *expected) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception:
        traceback.print_exc()
        print(BUG_LINE, file=sys.stderr)
        return EXIT_BUG


def main(argv=None):
    args = build_parser().parse_args(argv)
    return run_guarded(args.handler, args)
