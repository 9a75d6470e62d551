"""Headless Auto-blend: render-and-blend a .blend file, add it to a training set, or train a model.

Inside Blender (arguments after ``--``)::

    blender -b scene.blend --python-exit-code 1 --python addon/batch.py -- --time 4 --model M --out DIR

With the bpy module (the .blend is the first argument)::

    python addon/batch.py scene.blend --time 4 --model M --out DIR
    python addon/batch.py scene.blend --samples 64 --model M --out DIR     (fixed work, reproducible)
    python addon/batch.py scene.blend --mode add-to-training --dataset D --time 4
    python addon/batch.py --mode train --dataset D --out M.json

``blend`` writes into DIR the A / B / weights / blended EXRs, a PNG preview, ``summary.json`` and
``<name>_blended.blend`` (the scene with its "Auto-blend" compositor group).  The service's work
directory is the folder that holds every path of the run (it reads and writes only inside it): a
service already running on that folder (another Blender session, another batch run) is used, else
one is started and stopped at the end.  Progress goes to stdout, errors to stderr.

Exit codes: 0 done; 2 bad arguments or inputs (missing file, no camera, unknown scene or algorithm
pair, unreadable model), one line on stderr; 3 the service is missing, failed to start or failed a
job; 4 another failure (a render or export error); 130 cancelled; 1 a bug (a traceback, then a line
asking to report it).
"""

import argparse
import contextlib
import importlib
import math
import os
import pathlib
import sys
import time
import traceback

EXIT_OK, EXIT_BUG, EXIT_USAGE, EXIT_SERVICE, EXIT_FAILED, EXIT_CANCELLED = 0, 1, 2, 3, 4, 130
MODES = ("blend", "add-to-training", "train")
MAX_TIME_S = 24 * 3600.0  # the service's limit of one render budget (docs/service.md)
MAX_SAMPLES = 1 << 20  # the service's limit of one fixed-work render
SEED_LIMIT = 2 ** 31


class OneLineParser(argparse.ArgumentParser):
    """argparse with its error on one line (no usage block), exit code 2."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def _package():
    """The add-on package: relative imports when imported as one, else the folder beside sys.path."""
    if __package__:
        return importlib.import_module(__package__)
    here = pathlib.Path(__file__).resolve().parent
    # ``python addon/batch.py`` puts addon/ first on sys.path, where our cycles.py would shadow
    # Blender's own "cycles" add-on when bpy starts: the package is imported from its parent instead.
    sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != here]
    sys.path.insert(0, str(here.parent))
    return importlib.import_module(here.name)


def script_args(argv):
    """The script's own arguments: after ``--`` inside Blender, after the script name otherwise."""
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def parse_args(args):
    parser = OneLineParser(prog="batch.py", description=__doc__.splitlines()[0])
    parser.add_argument("blend_file", nargs="?", help=".blend to open (bpy module only; Blender opens its own)")
    parser.add_argument("--mode", choices=MODES, default="blend")
    parser.add_argument("--time", type=float, help="seconds of rendering per algorithm (blend, add-to-training)")
    parser.add_argument("--samples", type=int, help="blend: a fixed amount of work instead of --time, the same "
                        "images on any machine: samples per pixel (Cycles, Mitsuba path) or SPPM iterations")
    parser.add_argument("--model", help="model file for blend (default: the bundled model)")
    parser.add_argument("--out", help="output folder (blend, add-to-training) or model file (train)")
    parser.add_argument("--dataset", help="training set folder (add-to-training, train)")
    parser.add_argument("--algorithms", default=None, help="algorithm pair, e.g. PATH_SPPM (default), "
                        "PATH_PATH, GUIDING_SPPM")
    parser.add_argument("--scene", help="scene name (default: the active scene)")
    parser.add_argument("--resolution", type=_resolution, help="render at WIDTHxHEIGHT pixels (100%%) "
                                                                "instead of the scene's output size")
    parser.add_argument("--reference-time", type=float, help="seconds of the reference render "
                        "(add-to-training; default: 16 x --time)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--interpreter", help="Python for the service (default: as in the preferences)")
    parser.add_argument("--project-root", help="folder with the trainer package (default: this checkout)")
    args = parser.parse_args(args)
    problem = _missing(args)
    if problem:
        parser.error(problem)
    return args


def _resolution(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}") from None
    if not (4 <= width <= 16384 and 4 <= height <= 16384):
        raise argparse.ArgumentTypeError(f"each side must be 4 to 16384 pixels, got {text!r}")
    return width, height


def _missing(args):
    needs = {"blend": ("out",), "add-to-training": ("time", "dataset"), "train": ("dataset", "out")}
    missing = [f"--{name}" for name in needs[args.mode] if getattr(args, name) is None]
    if args.mode == "blend" and (args.time is None) == (args.samples is None):
        missing.append("one of --time and --samples" if args.time is None else "--time or --samples, not both")
    if missing:
        return f"mode {args.mode} needs {', '.join(missing)}"
    if args.samples is not None and args.mode != "blend":
        return f"--samples is for mode blend (a training set is rendered at equal time), not {args.mode}"
    if args.samples is not None and not 2 <= args.samples <= MAX_SAMPLES:
        return f"--samples must be a whole number from 2 to {MAX_SAMPLES}, got {args.samples}"
    for option, value in (("--time", args.time), ("--reference-time", args.reference_time)):
        if value is not None and not (math.isfinite(value) and 0 < value <= MAX_TIME_S):
            return f"{option} must be a positive number of seconds up to {MAX_TIME_S:g}, got {value}"
    if not 0 <= args.seed < SEED_LIMIT:
        return f"--seed must be in [0, 2^31), got {args.seed}"
    return None


class ProgressPrinter:
    """Prints each progress line once: a polled service job repeats its status between changes."""

    def __init__(self):
        self.last = None

    def __call__(self, fraction, message):
        line = f"[{fraction * 100:5.1f}%] {message}"
        if line != self.last:
            print(line, flush=True)
            self.last = line


def _open_scene(bpy, args):
    if args.blend_file:
        path = pathlib.Path(args.blend_file)
        if not path.is_file():
            raise FileNotFoundError(f"blend file not found: {path}")
        bpy.ops.wm.open_mainfile(filepath=str(path.resolve()))
    scene = bpy.data.scenes.get(args.scene) if args.scene else bpy.context.scene
    if scene is None:
        raise LookupError(f"no scene {args.scene!r} in {bpy.data.filepath or 'the open file'}; "
                          f"scenes: {', '.join(s.name for s in bpy.data.scenes)}")
    bpy.context.window.scene = scene  # export evaluates the window's scene
    if args.resolution:
        scene.render.resolution_x, scene.render.resolution_y = args.resolution
        scene.render.resolution_percentage = 100
    return scene


@contextlib.contextmanager
def _service(pkg, args, paths):
    """The service, with its work directory at the common folder of ``paths``: a running one of
    that folder, else one started here and stopped at the end.  A request that cannot reach a
    service started here says how its process ended (a crash, its exit code, its log)."""
    defaults = pkg.preferences
    workdir = pathlib.Path(os.path.commonpath([str(pathlib.Path(p).resolve()) for p in paths]))
    process = pkg.service_client.launch(args.interpreter or defaults.default_interpreter(),
                                        args.project_root or defaults.default_project_root(), workdir)
    verb = "using the running service" if process.shared else "starting the service"
    print(f"{verb} (work directory {workdir})", flush=True)
    try:
        for _ in process.ready_steps():
            time.sleep(0.1)
        yield process.client
    except pkg.service_client.ServiceUnreachable as err:
        ended = process.ended()
        if ended is None:
            raise
        raise pkg.service_client.ServiceError(f"{err}\n{ended}") from err
    finally:
        process.stop()


def run(pkg, args):
    import bpy

    pipeline, props = pkg.pipeline, pkg.properties
    progress = ProgressPrinter()
    algorithms = args.algorithms or props.DEFAULT_PAIR
    props.pair_settings(algorithms)  # an unknown pair fails before any work
    out = pathlib.Path(args.out).resolve() if args.out else None
    if args.mode == "train":
        with _service(pkg, args, [args.dataset, out.parent]) as client:
            pipeline.train_model(args.dataset, out, client, progress)
        print(f"model written: {out}")
        return
    scene = _open_scene(bpy, args)
    if args.mode == "add-to-training":
        dataset = pathlib.Path(args.dataset).resolve()
        out = out or dataset.parent / "captures" / pipeline.scene_key(scene)
        with _service(pkg, args, [dataset, out]) as client:
            pipeline.add_to_training_set(scene, out, dataset, args.time, client, progress,
                                         algorithms=algorithms, seed=args.seed,
                                         reference_time_s=args.reference_time)
        print(f"scene {scene.name!r} added to {dataset}")
        return
    model = args.model or pkg.preferences.BUNDLED_MODEL
    pipeline.load_model_for(model, algorithms)  # a model of another pair fails before the service starts
    with _service(pkg, args, [out]) as client:
        files = pipeline.render_and_blend(scene, out, args.time, model, client, progress,
                                          algorithms=algorithms, seed=args.seed, samples=args.samples)
    saved = out / f"{pathlib.Path(bpy.data.filepath).stem or 'scene'}_blended.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(saved), copy=True)
    print(f"blended: {files['blended']}\npreview: {files['preview']}\nsummary: {files['summary']}\n"
          f"blend file: {saved}")
    _report_summary(pipeline, pipeline.read_summary(files["summary"]))


def _report_summary(pipeline, summary):
    """The budgets on stdout; the job's warnings (disagreement, missed budgets) on stderr."""
    for line in pipeline.budget_lines(summary):
        print(line)
    for warning in summary["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)


def main(argv=None):
    pkg = _package()
    args = parse_args(script_args(sys.argv if argv is None else argv))
    for module in ("preferences", "properties", "service_client", "pipeline"):
        importlib.import_module(f"{pkg.__name__}.{module}")
    try:
        run(pkg, args)
    except pkg.pipeline.Cancelled as err:
        print(f"cancelled: {err}", file=sys.stderr)
        return EXIT_CANCELLED
    except KeyboardInterrupt:
        print("cancelled by the user", file=sys.stderr)
        return EXIT_CANCELLED
    except pkg.service_client.ServiceError as err:
        print(f"service error: {err}", file=sys.stderr)
        return EXIT_SERVICE
    except (OSError, LookupError, ValueError, pkg.pipeline.PipelineError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except RuntimeError as err:
        print(f"failed: {err}", file=sys.stderr)
        return EXIT_FAILED
    except Exception:
        traceback.print_exc()
        print("This is a bug in Auto-blend, not a problem with the input: please report it with the "
              "traceback above and the command line.", file=sys.stderr)
        return EXIT_BUG
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
