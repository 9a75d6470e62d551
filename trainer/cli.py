"""``python -m trainer``: one argparse parser with a subcommand per job of the training service.

Each subcommand is a table row (name, handler, help, options); ``build_parser`` turns the table
into the parser, so every option has its help text in one place.  Heavy modules are imported inside
the handlers so that ``--help`` and unrelated subcommands stay fast.
"""

import argparse
import pathlib
import sys
import tempfile

import numpy as np

DEFAULT_MAX_PIXELS = 4096


def _train(args):
    from addon.core.model import save_model
    from trainer.dataset import Dataset
    from trainer.evaluate import train_forest
    dataset = Dataset.open(args.dataset)
    forest, names = train_forest(dataset, dataset.scenes, args.max_pixels, args.seed)
    metadata = {"dataset": str(args.dataset), "scenes": dataset.scenes, "seed": args.seed}
    save_model(args.out, forest.to_model(names, metadata).compacted())
    print(f"trained on {len(dataset.scenes)} scene(s), {len(names)} feature columns -> {args.out}")


def _blend(args):
    from addon.core.blend import blend
    from addon.core.infer import predict_renders
    from addon.core.model import load_model
    from trainer.exr import read_exr, rgb, write_exr
    model = load_model(args.model)
    a, b = read_exr(args.a), read_exr(args.b)
    if a.size != b.size:
        raise SystemExit(f"error: {args.a} is {a.size[0]}x{a.size[1]} but {args.b} is {b.size[0]}x{b.size[1]}")
    w, valid = predict_renders(model, (a.channels, b.channels))
    blended = blend(w, rgb(a), rgb(b))
    write_exr(args.out, {c: blended[..., i] for i, c in enumerate("RGB")}, {"algorithm": "autoblend"})
    if args.weights:
        write_exr(args.weights, {"weight": w}, {"meaning": "share of A (--a)"})
    print(f"blended {a.size[0]}x{a.size[1]}: mean weight of A {float(w.mean()):.3f}, "
          f"{int((~valid).sum())} pixel(s) without features got 0.5 -> {args.out}")


def _evaluate(args):
    from trainer.dataset import Dataset
    from trainer.evaluate import format_table, leave_one_out, write_results
    records = leave_one_out(Dataset.open(args.dataset), args.max_pixels, args.seed)
    write_results(records, args.out)
    print(format_table(records))
    print(f"results in {args.out}")


def _synth(args):
    from trainer.synthetic import SyntheticConfig, make_dataset
    config = SyntheticConfig(n_scenes=args.scenes, size=args.size, runs=args.runs, seed=args.seed)
    dataset = make_dataset(args.out, config)
    print(f"wrote {len(dataset.scenes)} synthetic scene(s) to {args.out}")


def _demo(args):
    from trainer.evaluate import format_table, leave_one_out, write_results
    from trainer.synthetic import SyntheticConfig, make_dataset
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
    from trainer.bench import main
    main(json_lines=args.json, quick=args.quick, suites=args.suite)


def _render(args):
    from trainer.mitsuba.render import render_cli
    return render_cli(args)


_MAX_PIXELS = (("--max-pixels",), dict(type=int, default=DEFAULT_MAX_PIXELS,
                                        help="training pixels sampled per capture (speed cap)"))
_SEED = (("--seed",), dict(type=int, default=0, help="random seed"))

COMMANDS = [
    ("train", _train, "train a blend forest on every scene of a dataset", [
        (("--dataset",), dict(required=True, type=pathlib.Path, help="dataset folder (with index.json)")),
        (("--out",), dict(required=True, type=pathlib.Path, help="model file to write (.npz)")),
        _MAX_PIXELS, _SEED]),
    ("blend", _blend, "blend two renders with a trained model", [
        (("--a",), dict(required=True, type=pathlib.Path, help="EXR of algorithm A (weight 1 = all A)")),
        (("--b",), dict(required=True, type=pathlib.Path, help="EXR of algorithm B")),
        (("--model",), dict(required=True, type=pathlib.Path, help="model file from 'train'")),
        (("--out",), dict(required=True, type=pathlib.Path, help="blended EXR to write")),
        (("--weights",), dict(type=pathlib.Path, help="also write the weight map to this EXR"))]),
    ("evaluate", _evaluate, "leave-one-scene-out errors of every blending method", [
        (("--dataset",), dict(required=True, type=pathlib.Path, help="dataset folder (with index.json)")),
        (("--out",), dict(required=True, type=pathlib.Path, help="folder for errors.csv/json/png")),
        _MAX_PIXELS, _SEED]),
    ("synth", _synth, "write a synthetic dataset", [
        (("--out",), dict(required=True, type=pathlib.Path, help="dataset folder to create")),
        (("--scenes",), dict(type=int, default=6, help="number of scenes")),
        (("--size",), dict(type=int, default=32, help="image width and height in pixels")),
        (("--runs",), dict(type=int, default=2, help="independent runs per budget")),
        _SEED]),
    ("demo", _demo, "synthetic end to end: dataset, leave-one-scene-out, error table", [
        (("--out",), dict(type=pathlib.Path, help="keep dataset and results here (default: a temp folder)")),
        (("--scenes",), dict(type=int, default=6, help="number of synthetic scenes")),
        _MAX_PIXELS, _SEED]),
    ("bench", _bench, "print the benchmark figures", [
        (("--json",), dict(action="store_true", help="one JSON object per line: name, value, unit")),
        (("--quick",), dict(action="store_true", help="smaller workloads (for tests)")),
        (("--suite",), dict(action="append", metavar="MODULE",
                            help="run only this suite module (repeatable; default: every suite)"))]),
    ("render", _render, "render a scene package with Mitsuba 3 or LuxCore for a time budget", [
        (("--scene",), dict(required=True, type=pathlib.Path, help="scene package folder (scene.json)")),
        (("--algorithm",), dict(required=True, choices=["path", "sppm", "lux_bdpt", "lux_mlt", "lux_vcm"],
                                       help="rendering algorithm (lux_*: LuxCore)")),
        (("--time",), dict(required=True, type=float, help="time budget in seconds")),
        (("--seed",), dict(type=int, default=0, help="seed of the first pass")),
        (("--out",), dict(required=True, type=pathlib.Path, help="EXR file to write")),
        (("--spp-per-pass",), dict(type=int, default=4, help="samples per pixel of each short pass"))]),
]


def build_parser():
    """The one parser of ``python -m trainer``."""
    parser = argparse.ArgumentParser(prog="python -m trainer", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, handler, help_text, options in COMMANDS:
        sub = commands.add_parser(name, help=help_text, description=help_text)
        for flags, kwargs in options:
            sub.add_argument(*flags, **kwargs)
        sub.set_defaults(handler=handler)
    from trainer.service import add_serve_parser  # the service's options live beside its settings table
    add_serve_parser(commands)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    from addon.core.model import ModelFileError
    from trainer.dataset import DatasetError
    from trainer.exr import ExrError
    try:
        return args.handler(args) or 0
    except (DatasetError, ExrError, ModelFileError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
