"""The training-set builder: per scene a reference and the pair's A and B at budgets x runs.

``build(dataset, blend_files, config)`` fills a dataset folder in the layout of docs/dataset.md from
``.blend`` files (``blend_files/make_scenes.py`` makes the bundled ten) for ``config.pair``
(``trainer/algorithms.py``, default Cycles path tracing + SPPM).  Per scene, one Dask task:

1. a bpy subprocess (``blend_files/cycles_capture.py``; the trainer never imports bpy) exports the
   scene package at ``config.resolution`` and renders the Cycles runs of the pair's Cycles members
   (``cycles_path``, ``cycles_guiding``) that are not complete yet; a pair without Cycles only
   exports the package;
2. each Cycles file is filed as ``a.exr`` / ``b.exr`` with a header naming its algorithm, budget and seed;
3. the Mitsuba reference (``path``, ``reference_time_s``) and every non-Cycles member's runs are
   rendered here (``trainer.jobs.render_package``: Mitsuba, or LuxCore for ``lux_*``).
A scene a member's renderer refuses (LuxCore: textures, rough lobes, point / spot lights,
environment maps; a ``ScenePackageError``, checked before any render) is skipped for that pair with
a note naming the scene and the reason; ``skipped.json`` in the set lists them.
Seeds and file names come from the dataset job's plan (``trainer/jobs.py``), so a set built here and
one filled by the service's ``dataset`` job number their renders the same way.

One render at a time, by default: equal-time budgets mean nothing when two renders share the two
cores, so the default cluster is a local one with one worker of one thread (in this process), and
each task renders its scene's files one after another.  Pass a ``dask.distributed.Client`` of a
real cluster (one single-threaded worker per machine, a shared file system) to spread scenes out.

Resumable: a render whose file already holds the same algorithm, budget and seed is kept; the index
lists a scene only once all its files exist, and is rewritten (atomically) after every scene.
``trainset.json`` records the configuration; resuming with a different one is refused.

Crops of a production frame: ``Config(frame=(1280, 720), resolution=256)`` captures the centred
256x256 square of a 1280x720 frame (Blender's render border, the package camera's crop), so a
pixel has the footprint of the frame's and SPPM its photon count per iteration
(trainer/render/mitsuba/sppm.py).  A crop rendered for the frame's budget would get ~14x the
frame's samples, and SPPM's photon pass costs the same whatever the crop, so each render is instead
a fixed amount of work: the samples (Cycles, the path tracer) or iterations (SPPM) the whole frame
gets in its budget on this machine, from seconds per sample measured once per scene on the whole
frame (``.work/<scene>/rates.json``, from the CPU time of a 5- and a 1-sample render, so that the
machine's load does not change them).  The header keeps the
budget; the reference is ``reference_time_s`` of path tracing of the crop.

Random scenes: ``build(..., random_seeds=[0, 1, ...])`` adds the training set's random scene of each
seed (``blend_files/random_scene.py``'s ``training_scene``, scene name ``random_<seed>``) beside the
.blend files; the capture generates it into ``.work/random_<seed>/scene.blend`` the first time
(deterministic per seed) and reuses it after, so it is captured and rendered like a bundled scene.
``TEST_SEEDS`` (1000-1019) are the untouched test split: ``build_from_folder`` (the ``trainset``
command) refuses them and ``train_model`` refuses a set that holds one; only ``bench/testsplit.py``
builds them, into a set of their own, to evaluate a final model.

Shared renders: ``build(..., share=[other sets])`` copies a missing file from another set instead
of rendering it when that set has the same file (same relative path, algorithm, budget, seed and
algorithm version), the same resolution, path length and seed in its ``trainset.json``, and a
byte-identical scene package of the scene.  Sets of different pairs share their references this way
(``scene/reference.exr`` is the same render whatever the pair), and pairs with the same member at
the same place (SPPM as A of ``sppm+lux_bdpt`` and ``sppm+lux_mlt``) share its runs too.
"""

import dataclasses
import hashlib
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from addon.core.atomic import write_bytes
from addon.core.budget import seconds_per_sample
from addon.core.scene_package import ScenePackageError
from trainer.data import dataset as ds
from trainer.data.exr import read_exr, write_exr
from trainer.algorithms import ALGORITHMS, DEFAULT_PAIR, parse_pair
from trainer.data import assemble
from trainer.render.dispatch import render_package
from trainer.progress import progress

ROOT = pathlib.Path(__file__).resolve().parents[2]
BLEND_FILES = ROOT / "blend_files"
CAPTURE_MODULE = "blend_files.cycles_capture"  # run with ROOT on PYTHONPATH
# The header / index name of a pair member where it is not the member's own name: sets built
# before pairs were configurable call Cycles path tracing "cycles"; keeping it lets them resume.
FILE_NAMES = {"cycles_path": "cycles"}
REFERENCE_ALGORITHM = "path"
CONFIG_FILE = "trainset.json"
SKIPPED_FILE = "skipped.json"
WORK = ".work"  # per-scene package and raw Cycles files, inside the dataset folder
# The untouched test split (README "Which choices were made on which split"): no training set
# may hold these random scenes.
TEST_SEEDS = range(1000, 1020)


class TrainsetError(RuntimeError):
    """A capture that failed or a dataset folder that cannot be resumed; the message names it."""


@dataclasses.dataclass(frozen=True)
class Config:
    """What a training set is made of.  Budgets double so that "A alone with the full time 2T" of
    a blend at budget T is the render at the next budget (trainer/evaluate/records.py)."""

    resolution: int = 64
    budgets: tuple = (0.5, 1.0, 2.0, 4.0)
    runs: int = 5
    reference_time_s: float = 60.0
    max_path_length: int = 10
    seed: int = 0
    pair: str = DEFAULT_PAIR.name
    # The seed of the first capture (the next ones count up from it); None: ``seed`` + 1.  A rebuild
    # with other captures and the same references (``--share`` the first build) changes only this.
    capture_seed: int = None
    # Crops of a production frame (``frame`` = (width, height)): each capture is the centred
    # ``resolution`` x ``resolution`` crop (Blender's render border), rendered with the work the
    # whole frame gets in each budget on this machine (module docstring, "Crops").
    frame: tuple = None

    def __post_init__(self):
        parse_pair(self.pair)  # a PairError (a ValueError) names a bad pair
        if self.resolution < 1 or self.runs < 1 or self.max_path_length < 2:
            raise ValueError(f"resolution and runs must be >= 1, max_path_length >= 2: {self}")
        if not self.budgets or min(self.budgets) <= 0 or self.reference_time_s <= 0:
            raise ValueError(f"budgets and reference_time_s must be positive: {self}")
        object.__setattr__(self, "budgets", tuple(float(b) for b in self.budgets))
        if self.frame is not None:
            frame = tuple(int(v) for v in self.frame)
            if len(frame) != 2 or min(frame) < self.resolution:
                raise ValueError(f"frame must be (width, height), each at least the crop's {self.resolution} px: "
                                 f"{self.frame}")
            object.__setattr__(self, "frame", frame)

    def as_dict(self):
        # No "frame" or "capture_seed" key when unset: the sets built before they existed resume.
        values = {**dataclasses.asdict(self), "budgets": list(self.budgets)}
        if self.capture_seed is None:
            del values["capture_seed"]
        if self.frame is None:
            del values["frame"]
        else:
            values["frame"] = list(self.frame)
        return values

    def render_seconds(self, n_scenes):
        """Render time the set asks for (compilation, scene loading and start-up come on top)."""
        return n_scenes * (self.reference_time_s + 2 * self.runs * sum(self.budgets))


# The settings of the set of the bundled scenes and 60 random ones (``--random-seeds 0-59``) and of
# the test split's set, sized so that the three build in 60 minutes on a 2-core machine
# (docs/trainset.md: per-scene times, reference noise).
LARGE_SET = Config(resolution=32, budgets=(0.25, 0.5, 1.0), runs=2, reference_time_s=20.0)
# The ten bundled scenes at 256x256 (no random ones): 1-4 s at 256x256 give a pixel the samples 30-120 s
# give it at 1920x1080 (31.6x the pixels); trained on together with ``LARGE_SET``'s set
# (``train_model`` of both) and held out of both by the bench's 256x256 leave-one-out
# (docs/trainset.md: build time, reference noise).
BUNDLED_256 = Config(resolution=256, budgets=(1.0, 2.0, 4.0), runs=2, reference_time_s=120.0)
# The ten bundled scenes as 256x256 crops of a 1280x720 frame at 15-60 s per algorithm: a pixel gets
# the samples a 720p job of that budget gives it (about what 35-135 s give at 1920x1080).
CROPS_720P = Config(resolution=256, budgets=(15.0, 30.0, 60.0), runs=2, reference_time_s=120.0, frame=(1280, 720))


def algorithms(pair):
    """{"a": name, "b": name} a pair's files carry in their header and the index lists."""
    pair = parse_pair(pair)
    return {key: FILE_NAMES.get(member, member) for key, member in (("a", pair.a), ("b", pair.b))}


def skipped(dataset):
    """{scene: reason} of the scenes a set's pair refused (empty when none, or nothing built)."""
    path = pathlib.Path(dataset) / SKIPPED_FILE
    return json.loads(path.read_text("utf-8")) if path.exists() else {}


def blend_scenes(folder=BLEND_FILES):
    """{scene name: .blend path} of every .blend in ``folder``."""
    return {path.stem: path for path in sorted(pathlib.Path(folder).glob("*.blend"))}


def random_name(seed):
    """The scene name of a random scene: ``random_<seed>``."""
    return f"random_{int(seed)}"


def test_split_names():
    """The scene names of the test split."""
    return {random_name(seed) for seed in TEST_SEEDS}


def _random_files(dataset, seeds):
    """{scene name: (where its .blend is generated, seed)} of random scenes in a set's work folder."""
    return {random_name(seed): (pathlib.Path(dataset) / WORK / random_name(seed) / "scene.blend", int(seed))
            for seed in seeds}


def _log(message):
    print(message, file=sys.stderr, flush=True)


# ---- one scene (one Dask task) ------------------------------------------------------------------

def build_scene(blend, dataset, scene, config, python=sys.executable, share=(), random_seed=None):
    """Render (or copy from a ``share`` set) every missing file of one scene; return its index entry
    (None when the pair refuses the scene, with the reason in ``refused``) and what was done.
    With ``random_seed``, ``blend`` is generated as that seed's random scene if it does not exist."""
    dataset, start = pathlib.Path(dataset), time.perf_counter()
    pair = parse_pair(config.pair)
    members = {"a": pair.a, "b": pair.b}
    plan = assemble.plan(scene, algorithms(pair.name), config.budgets, config.runs, config.reference_time_s,
                         REFERENCE_ALGORITHM, config.seed, config.capture_seed)
    todo = [step for step in plan if not assemble.complete_render(dataset / step.relative, step)]
    work = dataset / WORK / scene
    cycles = [step for step in todo if step.key in members and _renderer(members[step.key]) == "blender"]
    raw = [_raw_step(work, step, members[step.key]) for step in cycles]
    checked = "luxcore" in {_renderer(member) for member in members.values()}
    rates = _frame_rates(python, blend, work, config, members, random_seed) if config.frame else None
    if rates is not None:   # crops: each render is the whole frame's work in its budget
        for step in raw:
            step["samples"] = _work(rates, "cycles", step["time_s"])
    if checked or not raw:
        _capture(python, blend, work, config, [], random_seed)  # the package alone: checked before Cycles renders
    result = {"scene": scene, "refused": _refusal(work / "package") if checked else None, "entry": None,
              "skipped": len(plan) - len(todo)}
    if result["refused"]:
        return {**result, "rendered": 0, "copied": 0, "seconds": time.perf_counter() - start}
    if raw:
        _capture(python, blend, work, config, raw, random_seed)
    for step, raw_step in zip(cycles, raw):
        _file_cycles(raw_step, dataset / step.relative, step)
    sources = _share_sources(share, scene, config, work / "package")

    def out_path(step):
        (dataset / step.relative).parent.mkdir(parents=True, exist_ok=True)
        return dataset / step.relative

    def shared(step):
        return next((s / step.relative for s in sources if assemble.complete_render(s / step.relative, step)), None)

    def copy(source, out, step):
        _log(f"{scene}: {step.algorithm} {step.time_s:g} s <- {source}")
        write_bytes(out, source.read_bytes())

    def render(step, out, _start, _end):
        _log(f"{scene}: {step.algorithm} {step.time_s:g} s -> {step.relative}")
        if rates is None or step.key == "reference":   # a crop's reference: its own time on the crop
            render_package(work / "package", step.algorithm, step.time_s, step.seed, out)
        else:
            render_package(work / "package", step.algorithm, None, step.seed, out,
                           samples=_work(rates, step.algorithm, step.time_s))
            _set_budget(out, step.time_s)

    made = assemble.assemble([step for step in todo if step not in cycles], out_path, render, shared, copy)
    return {**result, "entry": assemble.scene_entry(scene, config.budgets, config.runs, plan[0].relative),
            "rendered": len(todo) - len(made["copied"]), "copied": len(made["copied"]),
            "seconds": time.perf_counter() - start}


def _share_sources(share, scene, config, package):
    """The ``share`` sets whose renders of ``scene`` are interchangeable with this set's: same
    resolution, path length and seed, and a byte-identical scene package."""
    same = ("resolution", "max_path_length", "seed")
    ours, sources = None, []
    for other in map(pathlib.Path, share):
        settings = other / CONFIG_FILE
        if not settings.is_file() or not (other / WORK / scene / "package").is_dir():
            continue
        theirs = json.loads(settings.read_text("utf-8"))
        if not all(theirs.get(key) == getattr(config, key) for key in same) or \
                theirs.get("frame") != config.as_dict().get("frame"):
            continue
        ours = ours or _digest(package)
        if _digest(other / WORK / scene / "package") == ours:
            sources.append(other)
    return sources


def _digest(folder):
    """SHA-256 over the relative paths and bytes of every file in ``folder``."""
    digest = hashlib.sha256()
    for path in sorted(p for p in pathlib.Path(folder).rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(folder)).encode("utf-8") + b"\0" + path.read_bytes())
    return digest.hexdigest()


def _renderer(member):
    return ALGORITHMS[member].renderer


def _refusal(package):
    """Why LuxCore cannot render ``package`` (its ScenePackageError), or None; checked before any
    render so that a refused scene costs no render time."""
    from trainer.render.luxcore.scene import convert
    try:
        convert(package)
    except ScenePackageError as err:
        return str(err)
    return None


def _raw_step(work, step, member):
    return {"out": str(work / "cycles" / step.relative.replace("/", "_")), "time_s": step.time_s, "seed": step.seed,
            "guiding": member == "cycles_guiding"}


def _frame_rates(python, blend, work, config, members, random_seed):
    """Seconds per sample (Cycles, the Mitsuba path tracer) or per iteration (SPPM) of the whole
    ``config.frame`` on this machine idle (``addon.core.budget.seconds_per_sample``: what every
    render costs once is left out, as an equal-time job's budget mostly buys samples), measured once
    per scene and kept in ``rates.json``."""
    path = work / "rates.json"
    cycles = [m for m in members.values() if _renderer(m) == "blender"]
    mitsuba = [m for m in members.values() if _renderer(m) != "blender"]
    needed = {"frame", *mitsuba, *(["cycles", "guiding"] if cycles else [])}
    if path.is_file():
        rates = json.loads(path.read_text("utf-8"))
        if rates.get("frame") == list(config.frame) and set(rates) >= needed and (
                not cycles or rates["guiding"] == (cycles[0] == "cycles_guiding")):
            return rates
    rates = {"frame": list(config.frame)}
    calibration = work / "rates_cycles.json"
    guiding = bool(cycles) and cycles[0] == "cycles_guiding"
    _capture(python, blend, work, config, [], random_seed, calibrate=calibration if cycles else None,
             guiding=guiding)
    if cycles:
        rates["guiding"] = guiding
        rates["cycles"] = json.loads(calibration.read_text("utf-8"))["cycles_s_per_sample"]
    for member in mitsuba:
        with tempfile.TemporaryDirectory(dir=work) as tmp:
            # The image alone (no class columns, as a job's reduced render nearly is): every
            # class of a 1280x720 frame would take ~19 GB.
            rates[member] = seconds_per_sample(lambda samples, member=member: render_package(
                work / "package_full", member, None, 0, pathlib.Path(tmp) / "rate.exr", samples=samples,
                columns=[]))
    _log(f"{work.name}: {config.frame[0]}x{config.frame[1]} frame rates (s per sample or iteration): "
         + ", ".join(f"{k} {v:.3f}" for k, v in rates.items() if k not in ("frame", "guiding")))
    ds.write_json(path, rates)
    return rates


def _work(rates, key, budget_s):
    """Samples (``"cycles"``, ``"path"``) or iterations (``"sppm"``) the whole frame gets in
    ``budget_s``: at least 1."""
    return max(1, int(budget_s / rates[key]))


def _set_budget(out, budget_s):
    """A fixed-work crop render's header with the budget it stands for (what the index, resume and
    the 2T comparison read)."""
    image = read_exr(out)
    write_exr(out, image.channels, {**image.header, "budget_s": float(budget_s)})


def _capture(python, blend, work, config, steps, random_seed=None, calibrate=None, guiding=False):
    """Export the package and render ``steps`` (none: export only) with Cycles in a bpy subprocess
    (generating ``blend`` first as the random scene of ``random_seed`` when given and missing)."""
    (work / "cycles").mkdir(parents=True, exist_ok=True)
    plan = work / "cycles_plan.json"
    ds.write_json(plan, steps)
    command = [str(python), "-m", CAPTURE_MODULE, str(blend), "--package", str(work / "package"),
               "--resolution", str(config.resolution), "--max-path-length", str(config.max_path_length),
               "--plan", str(plan)] + ([] if random_seed is None else ["--random-seed", str(random_seed)])
    if config.frame is not None:
        command += ["--frame", *map(str, config.frame)]
        command += [] if calibrate is None else ["--calibrate", str(calibrate)] + (["--guiding"] if guiding else [])
    env = {**os.environ, "BLENDER_USER_RESOURCES": os.environ.get("BLENDER_USER_RESOURCES", str(ROOT / ".blender-user")),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    with tempfile.TemporaryFile("w+") as errors:
        # stdout is read as it comes (one line per render: the progress); stderr only on failure.
        process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=errors, text=True)
        for line in process.stdout:
            if line.startswith("cycles "):
                _log(f"{work.name}: {line.rstrip()}")
        if process.wait() != 0:
            errors.seek(0)
            tail = "\n".join(errors.read().strip().splitlines()[-15:])
            raise TrainsetError(f"Cycles capture of {blend} failed (exit {process.returncode}):\n{tail}")


def _file_cycles(raw, target, step):
    """Write a Cycles render into the dataset with the header the dataset and resume need."""
    info = json.loads(pathlib.Path(f"{raw['out']}.json").read_text("utf-8"))
    if bool(info.get("guiding")) != raw["guiding"]:
        # The render must be what its header will say: a guiding render filed as plain path
        # tracing (or the reverse) would poison the set silently.
        raise TrainsetError(f"{raw['out']}: Cycles rendered with guiding={info.get('guiding')}, the plan asked for "
                            f"guiding={raw['guiding']} ({CAPTURE_MODULE} must pass the plan's 'guiding')")
    image = read_exr(raw["out"])
    header = {**image.header, "algorithm": step.algorithm, "budget_s": float(step.time_s), "seed": int(step.seed),
              "render_time": float(info["render_s"]), "samples": int(info["samples"]), "source": "cycles"}
    target.parent.mkdir(parents=True, exist_ok=True)
    write_exr(target, image.channels, header)
    os.unlink(raw["out"])
    os.unlink(f"{raw['out']}.json")


# ---- the whole set ------------------------------------------------------------------------------

def build(dataset, blend_files, config=Config(), client=None, share=(), random_seeds=()):
    """Build (or resume) the set of ``blend_files`` ({scene: path}) and of the random scenes of
    ``random_seeds`` in ``dataset``; return it opened.
    Scenes the pair refuses are left out of it and listed in ``skipped.json`` (``skipped()``);
    renders the ``share`` sets already have are copied (module docstring)."""
    dataset = pathlib.Path(dataset)
    sources = {name: (path, None) for name, path in blend_files.items()}
    clash = sorted(set(sources) & {random_name(seed) for seed in random_seeds})
    if clash:
        raise TrainsetError(f"scene name(s) {', '.join(clash)} given both as a .blend file and as a random seed")
    sources.update(_random_files(dataset, random_seeds))
    dataset.mkdir(parents=True, exist_ok=True)
    _check_config(dataset, config)
    index = _index(dataset, config)
    refused = {}
    own_client = client is None
    if own_client:
        client = _local_client()
    try:
        futures = [client.submit(build_scene, path, dataset, name, config, share=tuple(map(str, share)),
                                 random_seed=seed, key=f"scene-{name}", pure=False)
                   for name, (path, seed) in sorted(sources.items())]
        from dask.distributed import as_completed
        for future in progress(as_completed(futures), desc="training set", total=len(futures)):
            done = future.result()
            if done["refused"]:
                refused[done["scene"]] = done["refused"]
                print(f"note: {done['scene']} skipped for {config.pair}: {done['refused']}", flush=True)
                continue
            index["scenes"][done["scene"]] = done["entry"]
            ds.write_json(dataset / ds.INDEX, index)
            _log(f"{done['scene']}: {done['rendered']} rendered, {done['copied']} copied, {done['skipped']} kept, "
                 f"{done['seconds']:.0f} s")
    finally:
        if own_client:
            client.close()
            client.cluster.close()
    ds.write_json(dataset / SKIPPED_FILE, dict(sorted(refused.items())))
    if not index["scenes"]:
        raise TrainsetError(f"{dataset}: no scene could be built for {config.pair} (skipped: {refused})")
    ds.write_json(dataset / ds.INDEX, index)
    return ds.Dataset.open(dataset)


def open_built(dataset, config, scenes):
    """The set at ``dataset`` opened if it was built with ``config`` and its index lists every one of
    ``scenes``, else None (``build`` resumes it then).  Opening reads two JSON files; a resume would
    start a Blender per scene to export its package again, and regenerate a random scene's .blend
    when the set's ``.work`` folder was removed."""
    dataset = pathlib.Path(dataset)
    try:
        settings = {"pair": DEFAULT_PAIR.name, **json.loads((dataset / CONFIG_FILE).read_text("utf-8"))}
        opened = ds.Dataset.open(dataset)
    except (OSError, ValueError):   # no set yet, or one a resume must repair or refuse
        return None
    return opened if settings == config.as_dict() and set(scenes) <= set(opened.scenes) else None


def _local_client():
    from dask.distributed import Client, LocalCluster
    # One worker, one thread, in this process: one render at a time (see the module docstring).
    # Port 0: the scheduler's HTTP server always starts; a fixed port would clash between builds.
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0")
    return Client(cluster)


def _check_config(dataset, config):
    path = dataset / CONFIG_FILE
    if path.exists():
        # Sets started before pairs were configurable are the default pair.
        previous = {"pair": DEFAULT_PAIR.name, **json.loads(path.read_text("utf-8"))}
        if previous != config.as_dict():
            raise TrainsetError(f"{path}: the set was started with {previous}; this build asks for "
                                f"{config.as_dict()}; use another folder or the same settings")
    else:
        ds.write_json(path, config.as_dict())


def _index(dataset, config):
    return assemble.open_index(dataset, algorithms(config.pair), TrainsetError, pair=config.pair)


def train_model(dataset, out, max_pixels_per_capture=4096, seed=0):
    """Train the blend forest on every scene of a set built here, or of several (a list of folders,
    e.g. ``LARGE_SET``'s and ``BUNDLED_256``'s: one forest, ``trainer.learn.train.Sets``), and save it
    with what it was trained on (scenes, budgets, runs, resolution, reference time: the set's
    ``trainset.json``, a list of them for several sets) in its metadata."""
    from trainer.learn.train import train_and_save
    folders = [pathlib.Path(dataset)] if isinstance(dataset, (str, os.PathLike)) else list(map(pathlib.Path, dataset))
    for folder in folders:
        held = sorted(test_split_names() & set(ds.Dataset.open(folder).scenes))
        if held:
            raise TrainsetError(f"{folder} holds test-split scene(s) {', '.join(held)} (seeds {TEST_SEEDS.start}-"
                                f"{TEST_SEEDS.stop - 1} are reserved for evaluating a final model); refusing to train on it")
    settings = [json.loads((folder / CONFIG_FILE).read_text("utf-8")) for folder in folders]
    return train_and_save(folders[0] if len(folders) == 1 else folders, out, max_pixels_per_capture, seed,
                          metadata={"trainset": settings[0] if len(folders) == 1 else settings})


def build_from_folder(out, blend_files, scenes, config, scheduler=None, share=(), model=None, random_seeds=()):
    """``python -m trainer trainset``: build (or resume) the set of the .blend files in
    ``blend_files`` (only ``scenes`` when given) and of the random scenes of ``random_seeds`` into
    ``out``, then train ``model`` if given.  Seeds of the test split are refused."""
    reserved = sorted(set(random_seeds) & set(TEST_SEEDS))
    if reserved:
        raise TrainsetError(f"random seed(s) {', '.join(map(str, reserved))} belong to the untouched test split "
                            f"({TEST_SEEDS.start}-{TEST_SEEDS.stop - 1}): a training set may not hold them")
    files = blend_scenes(blend_files)
    if not files:
        raise TrainsetError(f"no .blend files in {blend_files}")
    unknown = sorted(set(scenes or []) - set(files))
    if unknown:
        raise TrainsetError(f"no .blend for scene(s) {', '.join(unknown)} in {blend_files}")
    client = None
    if scheduler:
        from dask.distributed import Client
        client = Client(scheduler)
    start = time.perf_counter()
    chosen = {name: files[name] for name in scenes} if scenes else files
    built = build(out, chosen, config, client, share, random_seeds)
    print(f"{len(built.scenes)} scene(s) in {out} ({len(skipped(out))} skipped); "
          f"{time.perf_counter() - start:.0f} s "
          f"({config.render_seconds(len(chosen) + len(random_seeds)):.0f} s of render budgets)")
    if model:
        trained = train_model(out, model, seed=config.seed)
        print(f"model {model}: {model.stat().st_size} bytes, trained in {trained['train_s']:.1f} s")
