"""The training-set builder: per scene a reference, Cycles (A) and SPPM (B) at budgets x runs.

``build(dataset, blend_files, config)`` fills a dataset folder in the layout of docs/dataset.md from
``.blend`` files (``blend_files/make_scenes.py`` makes the bundled ten).  Per scene, one Dask task:

1. a bpy subprocess (``blend_files/cycles_capture.py``; the trainer never imports bpy) exports the
   scene package at ``config.resolution`` and renders the Cycles runs that are not complete yet;
2. each Cycles file is filed as ``a.exr`` with a header naming its algorithm, budget and seed;
3. the Mitsuba reference (``path``, ``reference_time_s``) and the SPPM runs are rendered here.
Seeds and file names come from the dataset job's plan (``trainer/jobs.py``), so a set built here and
one filled by the service's ``dataset`` job number their renders the same way.

One render at a time, by default: equal-time budgets mean nothing when two renders share the two
cores, so the default cluster is a local one with one worker of one thread (in this process), and
each task renders its scene's files one after another.  Pass a ``dask.distributed.Client`` of a
real cluster (one single-threaded worker per machine, a shared file system) to spread scenes out.

Resumable: a render whose file already holds the same algorithm, budget and seed is kept; the index
lists a scene only once all its files exist, and is rewritten (atomically) after every scene.
``trainset.json`` records the configuration; resuming with a different one is refused.
"""

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from trainer import dataset as ds
from trainer.exr import read_exr, write_exr
from trainer.jobs import complete_render, dataset_plan, render_package
from trainer.progress import progress

ROOT = pathlib.Path(__file__).resolve().parent.parent
BLEND_FILES = ROOT / "blend_files"
CAPTURE_SCRIPT = BLEND_FILES / "cycles_capture.py"
ALGORITHMS = {"a": "cycles", "b": "sppm"}
REFERENCE_ALGORITHM = "path"
CONFIG_FILE = "trainset.json"
WORK = ".work"  # per-scene package and raw Cycles files, inside the dataset folder


class TrainsetError(RuntimeError):
    """A capture that failed or a dataset folder that cannot be resumed; the message names it."""


@dataclasses.dataclass(frozen=True)
class Config:
    """What a training set is made of.  Budgets double so that "A alone with the full time 2T" of
    a blend at budget T is the render at the next budget (trainer/evaluate.py)."""

    resolution: int = 64
    budgets: tuple = (0.5, 1.0, 2.0, 4.0)
    runs: int = 5
    reference_time_s: float = 60.0
    max_path_length: int = 10
    seed: int = 0

    def __post_init__(self):
        if self.resolution < 1 or self.runs < 1 or self.max_path_length < 2:
            raise ValueError(f"resolution and runs must be >= 1, max_path_length >= 2: {self}")
        if not self.budgets or min(self.budgets) <= 0 or self.reference_time_s <= 0:
            raise ValueError(f"budgets and reference_time_s must be positive: {self}")
        object.__setattr__(self, "budgets", tuple(float(b) for b in self.budgets))

    def as_dict(self):
        return {**dataclasses.asdict(self), "budgets": list(self.budgets)}

    def render_seconds(self, n_scenes):
        """Render time the set asks for (compilation, scene loading and start-up come on top)."""
        return n_scenes * (self.reference_time_s + 2 * self.runs * sum(self.budgets))


def blend_scenes(folder=BLEND_FILES):
    """{scene name: .blend path} of every .blend in ``folder``."""
    return {path.stem: path for path in sorted(pathlib.Path(folder).glob("*.blend"))}


def _log(message):
    print(message, file=sys.stderr, flush=True)


# ---- one scene (one Dask task) ------------------------------------------------------------------

def build_scene(blend, dataset, scene, config, python=sys.executable):
    """Render every missing file of one scene; return its index entry and what was done."""
    dataset, start = pathlib.Path(dataset), time.perf_counter()
    plan = dataset_plan(ds, scene, ALGORITHMS, config.budgets, config.runs, config.reference_time_s,
                         REFERENCE_ALGORITHM, config.seed)
    todo = [step for step in plan if not complete_render(dataset / step[0], step[1], step[2], step[3])]
    work = dataset / WORK / scene
    cycles = [step for step in todo if step[4] == "a"]
    _capture(python, blend, work, config, [_raw_step(work, step) for step in cycles])
    for step in cycles:
        _file_cycles(_raw_step(work, step)["out"], dataset / step[0], step)
    for relative, algorithm, time_s, seed, _ in (step for step in todo if step[4] != "a"):
        _log(f"{scene}: {algorithm} {time_s:g} s -> {relative}")
        render_package(work / "package", algorithm, time_s, seed, dataset / relative, progress=None)
    renders = [{"budget": budget, "run": run, **{key: ds.render_path(scene, budget, run, key) for key in "ab"}}
               for budget in config.budgets for run in range(config.runs)]
    return {"scene": scene, "entry": {"reference": plan[0][0], "renders": renders},
            "rendered": len(todo), "skipped": len(plan) - len(todo), "seconds": time.perf_counter() - start}


def _raw_step(work, step):
    relative, _, time_s, seed, _ = step
    return {"out": str(work / "cycles" / relative.replace("/", "_")), "time_s": time_s, "seed": seed}


def _capture(python, blend, work, config, steps):
    """Export the package and render ``steps`` with Cycles in a bpy subprocess."""
    (work / "cycles").mkdir(parents=True, exist_ok=True)
    plan = work / "cycles_plan.json"
    ds.write_json(plan, steps)
    command = [str(python), str(CAPTURE_SCRIPT), str(blend), "--package", str(work / "package"),
               "--resolution", str(config.resolution), "--max-path-length", str(config.max_path_length),
               "--plan", str(plan)]
    env = {**os.environ, "BLENDER_USER_RESOURCES": os.environ.get("BLENDER_USER_RESOURCES",
                                                                   str(ROOT / ".blender-user"))}
    with tempfile.TemporaryFile("w+") as errors:
        # stdout is read as it comes (one line per render: the progress); stderr only on failure.
        process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=errors, text=True)
        for line in process.stdout:
            if line.startswith("cycles "):
                _log(f"{pathlib.Path(blend).stem}: {line.rstrip()}")
        if process.wait() != 0:
            errors.seek(0)
            tail = "\n".join(errors.read().strip().splitlines()[-15:])
            raise TrainsetError(f"Cycles capture of {blend} failed (exit {process.returncode}):\n{tail}")


def _file_cycles(raw, target, step):
    """Write a Cycles render into the dataset with the header the dataset and resume need."""
    info = json.loads(pathlib.Path(f"{raw}.json").read_text("utf-8"))
    image = read_exr(raw)
    header = {**image.header, "algorithm": ALGORITHMS["a"], "budget_s": float(step[2]), "seed": int(step[3]),
              "render_time": float(info["render_s"]), "samples": int(info["samples"]), "source": "cycles"}
    target.parent.mkdir(parents=True, exist_ok=True)
    write_exr(target, image.channels, header)
    os.unlink(raw)
    os.unlink(f"{raw}.json")


# ---- the whole set ------------------------------------------------------------------------------

def build(dataset, blend_files, config=Config(), client=None):
    """Build (or resume) the set of ``blend_files`` ({scene: path}) in ``dataset``; return it opened."""
    dataset = pathlib.Path(dataset)
    dataset.mkdir(parents=True, exist_ok=True)
    _check_config(dataset, config)
    index = _index(dataset)
    own_client = client is None
    if own_client:
        client = _local_client()
    try:
        futures = [client.submit(build_scene, path, dataset, name, config, key=f"scene-{name}", pure=False)
                   for name, path in sorted(blend_files.items())]
        from dask.distributed import as_completed
        for future in progress(as_completed(futures), desc="training set", total=len(futures)):
            done = future.result()
            index["scenes"][done["scene"]] = done["entry"]
            ds.write_json(dataset / ds.INDEX, index)
            _log(f"{done['scene']}: {done['rendered']} rendered, {done['skipped']} kept, "
                 f"{done['seconds']:.0f} s")
    finally:
        if own_client:
            client.close()
            client.cluster.close()
    return ds.Dataset.open(dataset)


def _local_client():
    from dask.distributed import Client, LocalCluster
    # One worker, one thread, in this process: one render at a time (see the module docstring).
    # Port 0: the scheduler's HTTP server always starts; a fixed port would clash between builds.
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0")
    return Client(cluster)


def _check_config(dataset, config):
    path = dataset / CONFIG_FILE
    if path.exists():
        previous = json.loads(path.read_text("utf-8"))
        if previous != config.as_dict():
            raise TrainsetError(f"{path}: the set was started with {previous}; this build asks for "
                                f"{config.as_dict()}; use another folder or the same settings")
    else:
        ds.write_json(path, config.as_dict())


def _index(dataset):
    if not (dataset / ds.INDEX).exists():
        return {"format": ds.FORMAT, "version": ds.VERSION, "algorithms": dict(ALGORITHMS), "scenes": {}}
    ds.Dataset.open(dataset)
    index = json.loads((dataset / ds.INDEX).read_text("utf-8"))
    if index["algorithms"] != ALGORITHMS:
        raise TrainsetError(f"{dataset / ds.INDEX}: holds algorithms {index['algorithms']}, not {ALGORITHMS}")
    return index


def train_model(dataset, out, max_pixels_per_capture=4096, seed=0):
    """Train the blend forest on every scene of a set built here and save it with what it was
    trained on (scenes, budgets, runs, resolution, reference time) in its metadata."""
    from addon.core.model import save_model
    from trainer.evaluate import train_forest
    dataset = pathlib.Path(dataset)
    opened = ds.Dataset.open(dataset)
    start = time.perf_counter()
    forest, names = train_forest(opened, opened.scenes, max_pixels_per_capture, seed)
    metadata = {"scenes": opened.scenes, "algorithms": opened.algorithms,
                "trainset": json.loads((dataset / CONFIG_FILE).read_text("utf-8")),
                "max_pixels_per_capture": max_pixels_per_capture, "seed": seed,
                "train_s": time.perf_counter() - start}
    save_model(out, forest.to_model(names, metadata))
    return metadata


def main(argv=None):
    import argparse
    parser = argparse.ArgumentParser(prog="python -m trainer.trainset", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, required=True, help="dataset folder (created or resumed)")
    parser.add_argument("--blend-files", type=pathlib.Path, default=BLEND_FILES, help="folder of .blend scenes")
    parser.add_argument("--scenes", nargs="*", help="scene names (default: every .blend in the folder)")
    parser.add_argument("--resolution", type=int, default=Config.resolution)
    parser.add_argument("--budgets", type=float, nargs="+", default=list(Config.budgets))
    parser.add_argument("--runs", type=int, default=Config.runs)
    parser.add_argument("--reference-time", type=float, default=Config.reference_time_s)
    parser.add_argument("--max-path-length", type=int, default=Config.max_path_length)
    parser.add_argument("--seed", type=int, default=Config.seed)
    parser.add_argument("--model", type=pathlib.Path, help="then train on the whole set and write this model")
    parser.add_argument("--scheduler", help="address of a Dask scheduler (default: a local one-worker cluster)")
    args = parser.parse_args(argv)
    files = blend_scenes(args.blend_files)
    unknown = sorted(set(args.scenes or []) - set(files))
    if unknown:
        parser.error(f"no .blend for scene(s) {', '.join(unknown)} in {args.blend_files}")
    config = Config(args.resolution, tuple(args.budgets), args.runs, args.reference_time, args.max_path_length,
                    args.seed)
    client = None
    if args.scheduler:
        from dask.distributed import Client
        client = Client(args.scheduler)
    start = time.perf_counter()
    chosen = {name: files[name] for name in args.scenes} if args.scenes else files
    built = build(args.out, chosen, config, client)
    print(f"{len(built.scenes)} scene(s) in {args.out}; {time.perf_counter() - start:.0f} s "
          f"({config.render_seconds(len(chosen)):.0f} s of render budgets)")
    if args.model:
        trained = train_model(args.out, args.model, seed=args.seed)
        print(f"model {args.model}: {args.model.stat().st_size} bytes, trained in {trained['train_s']:.1f} s")


if __name__ == "__main__":
    main()
