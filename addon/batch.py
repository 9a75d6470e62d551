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
one is started and stopped at the end.  Progress goes to stdout, each line with the time left,
errors to stderr.  Ctrl-C (SIGINT) cancels within a second, also while Cycles renders (``CtrlC``).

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
import shutil
import signal
import socket
import sys
import threading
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
    parser.add_argument("--model", help="model file for blend (default: the bundled model of the algorithm pair)")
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
    """Prints each progress line once (a polled service job repeats its status between changes),
    with the time left: the job's pace so far, smoothed (``core.eta``).  The job's shares of the bar
    follow its time (each render's budget is 40% of it), which is what makes that pace meaningful."""

    def __init__(self, eta, clock=time.monotonic):
        self.last = None
        self.clock = clock
        self.remaining = eta.RemainingTime(start_s=clock())
        self.format = eta.format_remaining

    def __call__(self, fraction, message):
        left = self.remaining.update(self.clock(), fraction)
        line = f"[{fraction * 100:5.1f}%] {message}"
        if line != self.last:
            print(f"{line} ({self.format(left)})", flush=True)
            self.last = line


class CtrlC:
    """Ctrl-C (SIGINT) that ends the job within a second, also while Blender renders.

    Python raises KeyboardInterrupt only when the main thread runs Python code: a Cycles render
    blocks it inside Blender for its whole budget, and Blender's Cycles add-on swallows the
    KeyboardInterrupt raised when the render returns, so the job carried on (measured: exit 0,
    39 s after the Ctrl-C).  ``signal.set_wakeup_fd`` wakes a thread at once instead.  It gives
    the main thread ``GRACE_S`` to take the KeyboardInterrupt (between two polls of the service it
    does: ``unwinding``) and ``CLEAN_EXIT_S`` to finish cancelling its service job; otherwise it ends
    the process: the service started here is stopped (SIGTERM: it cancels its running job and
    deletes that job's staged files), Cycles' unfinished render folder is deleted, exit 130.
    """

    GRACE_S = 0.5
    CLEAN_EXIT_S = 5.0
    # render_cycles' temporary folder in the output folder (addon/cycles.py).
    CYCLES_PARTIAL = ".cycles-*"

    def __init__(self):
        self.unwinding = threading.Event()
        self.service = None  # the ServiceProcess started here, once there is one
        self.out = None  # the folder Cycles renders into, once known
        self._wake, self._signal = socket.socketpair()
        self._signal.setblocking(False)
        # A job started in the background by a non-interactive shell inherits SIGINT ignored, and
        # Python then leaves it ignored: Ctrl-C and a test's SIGINT did nothing (seen in a loaded
        # stress run started with '&').  The job's contract is that SIGINT cancels it.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.set_wakeup_fd(self._signal.fileno(), warn_on_full_buffer=False)
        threading.Thread(target=self._watch, name="autoblend-ctrl-c", daemon=True).start()

    def _watch(self):
        while self._wake.recv(1) != bytes([signal.SIGINT]):
            pass
        if self.unwinding.wait(self.GRACE_S):
            time.sleep(self.CLEAN_EXIT_S)
        self.end()

    def end(self):
        """Stop the service started here, delete the unfinished Cycles render, exit 130 now."""
        if self.service is not None and self.service.popen.poll() is None:
            self.service.popen.terminate()
        for partial in pathlib.Path(self.out).glob(self.CYCLES_PARTIAL) if self.out else ():
            shutil.rmtree(partial, ignore_errors=True)
        print("cancelled by the user", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(EXIT_CANCELLED)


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
def _service(pkg, args, paths, ctrl_c):
    """The service, with its work directory at the common folder of ``paths``: a running one of
    that folder, else one started here and stopped at the end.  A request that cannot reach a
    service started here says how its process ended (a crash, its exit code, its log).  After a
    Ctrl-C the service stops once idle: the job's steps, closed as the KeyboardInterrupt unwinds,
    cancel the service job they follow."""
    defaults = pkg.preferences
    workdir = pathlib.Path(os.path.commonpath([str(pathlib.Path(p).resolve()) for p in paths]))
    process = pkg.service_client.launch(args.interpreter or defaults.default_interpreter(),
                                        args.project_root or defaults.default_project_root(), workdir)
    if not process.shared:
        ctrl_c.service = process
    verb = "using the running service" if process.shared else "starting the service"
    print(f"{verb} (work directory {workdir})", flush=True)
    try:
        for _ in process.ready_steps():
            time.sleep(0.1)
        yield process.client
    except KeyboardInterrupt:
        ctrl_c.unwinding.set()
        raise
    except pkg.service_client.ServiceUnreachable as err:
        ended = process.ended()
        if ended is None:
            raise
        raise pkg.service_client.ServiceError(f"{err}\n{ended}") from err
    finally:
        process.stop()


def run(pkg, args, ctrl_c):
    import bpy

    pipeline, props = pkg.pipeline, pkg.properties
    progress = ProgressPrinter(pkg.core.eta)
    algorithms = args.algorithms or props.DEFAULT_PAIR
    props.pair_settings(algorithms)  # an unknown pair fails before any work
    out = pathlib.Path(args.out).resolve() if args.out else None
    if args.mode == "train":
        with _service(pkg, args, [args.dataset, out.parent], ctrl_c) as client:
            pipeline.train_model(args.dataset, out, client, progress)
        print(f"model written: {out}")
        return
    scene = _open_scene(bpy, args)
    if args.mode == "add-to-training":
        dataset = pathlib.Path(args.dataset).resolve()
        out = out or dataset.parent / "captures" / pipeline.scene_key(scene)
        ctrl_c.out = out
        with _service(pkg, args, [dataset, out], ctrl_c) as client:
            pipeline.add_to_training_set(scene, out, dataset, args.time, client, progress,
                                         algorithms=algorithms, seed=args.seed,
                                         reference_time_s=args.reference_time)
        print(f"scene {scene.name!r} added to {dataset}")
        return
    model = args.model or pkg.preferences.default_model("", algorithms)
    pipeline.load_model_for(model, algorithms)  # a model of another pair fails before the service starts
    ctrl_c.out = out
    with _service(pkg, args, [out], ctrl_c) as client:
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
    for module in ("preferences", "properties", "service_client", "pipeline", "core.eta"):
        importlib.import_module(f"{pkg.__name__}.{module}")
    try:
        run(pkg, args, CtrlC())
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
