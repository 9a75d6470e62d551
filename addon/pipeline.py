"""The steps of "Render and blend", "Add this scene to training set" and "Train model".

Each job is a generator of ``Step``s: it yields before every stage and while it waits for the
service, and returns its result.  ``StepRunner`` drives one: ``run()`` to the end in this thread
(batch, ``execute``), or ``tick()`` once per timer event (the modal operators), so the same code
serves the UI and the command line.  Closing a generator (a cancel) cancels the service job it waits
for.  Cycles renders inside Blender and blocks for its time budget; everything else that is long
runs in the service.

Files of a render-and-blend run in its output folder (``FILES``): the scene package, the two full
renders with their path passes, the model (``model.npz``, a copy), the features (the model's threshold
codes: ``core/codes.py``), the four RGB EXRs A / B / weights / blended, a PNG
beside each (the renders through the scene's view transform, the weights as grey values) and
``summary.json``, all written atomically; the scene gets the "Auto-blend" compositor group.
Unless the scene's ``check_agreement`` is off, Cycles renders as two half-budget halves so that A has a
per-pixel variance like B's, and the job checks that A and B agree within their noise
(``addon/core/agreement.py``) and writes the disagreement map; a disagreement, a missed budget or a
busy machine does not stop the job: each is a line of ``summary.json``'s ``warnings``, and so are the
exporter's warnings (objects whose faces fight in one plane).
A.exr / B.exr are the compositor's inputs (``compositor.finite_inputs``: a non-finite value of one
is the other's) so that the group renders blended.exr; ``summary.json`` counts those pixels.
"""

import collections
import json
import pathlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import bpy
import numpy as np

from . import compositor, images
from .core import budget
from .core.atomic import write_bytes, write_text
from .properties import ALGORITHM_PAIRS, DEFAULT_PAIR, pair_label, pair_settings, recorded_algorithms, trainer_pair

Step = collections.namedtuple("Step", "fraction message waiting")
FILES = {
    "package": "package", "cycles": "cycles.exr", "mitsuba": "mitsuba.exr", "features": "features.npz",
    "a": "A.exr", "b": "B.exr", "weights": "weights.exr", "blended": "blended.exr",
    "a_preview": "A.png", "b_preview": "B.png", "weights_preview": "weights.png", "preview": "blended.png",
    "summary": "summary.json", "model": "model.npz",
    "disagreement": "disagreement.exr", "disagreement_preview": "disagreement.png",
}
# Files only a job with the agreement check on writes.
CHECK_FILES = ("disagreement", "disagreement_preview")
SUMMARY_FORMAT = "autoblend-blend-summary"


class PipelineError(RuntimeError):
    """A stage that cannot run or failed; the message names the scene, file or job."""


class Cancelled(Exception):
    """The user cancelled; the message names the stage that was running."""


class Progress:
    """A job's ``progress(fraction, message)`` that never goes back: a fraction below one already
    reported is reported as that one.  Safe to call from other threads (Cycles reports from its own)."""

    def __init__(self, progress):
        self.progress, self.fraction, self.lock = progress, 0.0, threading.Lock()

    def __call__(self, fraction, message):
        if self.progress is None:
            return
        with self.lock:
            self.fraction = max(self.fraction, fraction)
            self.progress(self.fraction, message)


class StepRunner:
    """Drive a step generator: ``tick`` advances one step, ``run`` to the end.

    ``progress(fraction, message)`` is called on each step, never with a smaller fraction than
    before (``Progress``); ``cancelled()`` is asked after each one.
    """

    def __init__(self, steps, progress=None, cancelled=None):
        self.steps = steps
        self.progress = progress if isinstance(progress, Progress) else Progress(progress)
        self.cancelled = cancelled
        self.step = Step(0.0, "starting", False)
        self.result = None
        self.done = False

    def tick(self):
        """Advance one step; True once the job has finished (``result`` is then set)."""
        try:
            self.step = next(self.steps)
        except StopIteration as stop:
            self.result, self.done = stop.value, True
            return True
        self.progress(self.step.fraction, self.step.message)
        if self.cancelled is not None and self.cancelled():
            self.cancel()
        return False

    def cancel(self):
        self.steps.close()
        raise Cancelled(f"cancelled during: {self.step.message}")

    def run(self, poll_s=0.25):
        while not self.tick():
            if self.step.waiting:
                time.sleep(poll_s)
        return self.result


def follow_job(service, job_type, params, start, end):
    """Submit a service job and yield its progress mapped onto [start, end]; return its result."""
    job_id = service.submit(job_type, params)
    jobs = service.follow(job_id, job_type)
    while True:
        try:
            status = next(jobs)
        except StopIteration as stop:
            return stop.value
        try:
            share = float(status.get("progress") or 0.0)
            detail = status.get("message") or status.get("status", "")
            yield Step(start + (end - start) * min(max(share, 0.0), 1.0), f"{job_type}: {detail}", True)
        except GeneratorExit:
            jobs.close()  # cancels the job on the service
            raise


def service_path(service, path):
    """A path as the service wants it: relative to its work directory, which it must lie in."""
    path = pathlib.Path(path).resolve()
    if service.workdir is None:
        return str(path)
    try:
        return str(path.relative_to(service.workdir.resolve()))
    except ValueError:
        raise PipelineError(f"{path} is outside the service work directory {service.workdir}; "
                            f"the service only reads and writes inside it") from None


# ------------------------------------------------------------------------------------------------
# Render and blend

def render_and_blend(scene, workdir, time_s, model_path, service, progress=None, cancelled=None,
                     algorithms=DEFAULT_PAIR, seed=0, check_agreement=None, samples=None):
    """Blocking "Render and blend": return the dict of result paths (``FILES`` keys)."""
    progress = Progress(progress)
    steps = render_and_blend_steps(scene, workdir, time_s, model_path, service, algorithms, seed, check_agreement,
                                   samples, report=progress)
    return StepRunner(steps, progress, cancelled).run()


def render_and_blend_steps(scene, workdir, time_s, model_path, service, algorithms=DEFAULT_PAIR, seed=0,
                           check_agreement=None, samples=None, report=None):
    """The job's steps; ``check_agreement`` None follows the scene's setting (``agreement_enabled``).

    ``report(fraction, message)``, when given, gets the progress inside the Cycles render, which
    blocks this thread: from a handler of Blender's render status, in Cycles' threads, so it must not
    touch Blender data (the batch job prints it; the panel passes none).

    ``time_s`` is each algorithm's equal-time budget.  ``samples`` (with ``time_s`` None) is a fixed
    amount of work instead, the same images on every machine however busy: that many samples per
    pixel for Cycles and the Mitsuba path tracer, that many SPPM iterations.  It is not an equal-time
    comparison, and the model was trained at equal time: use it to reproduce a result or to test.
    """
    guiding, integrator = pair_settings(algorithms)
    work = _check_work(time_s, samples)
    check_camera(scene)
    check = agreement_enabled(scene) if check_agreement is None else bool(check_agreement)
    model, model_warnings = load_model_for(model_path, algorithms)
    out = pathlib.Path(workdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {key: out / name for key, name in FILES.items() if check or key not in CHECK_FILES}

    yield Step(0.02, f"exporting scene {scene.name!r}", False)
    job_warnings = list(model_warnings)
    package = _export(scene, paths["package"], job_warnings)
    yield Step(0.05, f"Cycles render, {work}", False)
    cpu = [budget.read_cpu()]
    cycles = _render_cycles(scene, paths["cycles"], time_s, seed, guiding, variance=check, samples=samples,
                            progress=_cycles_progress(report, (0.05, 0.45), f"Cycles render, {work}"))
    cpu.append(budget.read_cpu())
    # Cycles renders whole samples: at a large frame it stops up to one short of its budget, and
    # Mitsuba then gets the same time (addon/core/budget.py).
    mitsuba_s = None if samples is not None else budget.matched_budget(time_s, cycles["render_s"])
    mitsuba = yield from follow_job(service, "render", {
        "package": service_path(service, package), "algorithm": integrator,
        **({"time_s": mitsuba_s} if samples is None else {"samples": int(samples)}),
        "seed": int(seed), "out": service_path(service, paths["mitsuba"]),
        # Only what the model reads: a 720p frame has hundreds of classes (trainer/render/columns.py).
        "columns": list(model.feature_names)}, 0.45, 0.85)
    cpu.append(budget.read_cpu())
    yield from follow_job(service, "features", {
        "a": service_path(service, paths["cycles"]), "b": service_path(service, paths["mitsuba"]),
        "model": service_path(service, _copy(model_path, paths["model"])),
        "out": service_path(service, paths["features"])},
        0.85, 0.9)
    yield Step(0.9, "predicting weights", False)
    a, b, weights, valid, variances = _predict(model, paths["features"])
    yield Step(0.95, "writing results", False)
    # The check's numpy work runs beside Blender's image writing (which lets other threads run).
    with ThreadPoolExecutor(1) as pool:
        compared = pool.submit(_compare, a, b, variances, mitsuba["header"]) if check else None
        blended = _write_images(scene, paths, a, b, weights)
        agreement = _agreement_outputs(paths, a, compared.result(), blended) if check else \
            {"checked": False, "reason": "turned off (scene.autoblend.check_agreement)"}
    budgets = {"Cycles": budget.budget_record(time_s, cycles["render_s"], cycles["samples"], "samples", *cpu[:2]),
               "Mitsuba": _mitsuba_budget(mitsuba["header"], *cpu[1:],
                                          matched_to="Cycles" if mitsuba_s not in (None, time_s) else None)}
    compositor.build_blend_group(scene, paths["a"], paths["b"], paths["weights"])
    summary = _summary(scene, time_s, samples, algorithms, model_path, cycles, mitsuba, a, b, weights, valid,
                       blended, paths)
    summary.update(agreement=agreement, budgets=budgets,
                   warnings=job_warnings + [w for w in [agreement.get("message")] if w] + budget.budget_warnings(budgets))
    _write_json(paths["summary"], summary)
    yield Step(1.0, "done", False)
    return {key: str(path) for key, path in paths.items()}


def agreement_enabled(scene):
    """The scene's ``autoblend.check_agreement``: the registered property, else the value a .blend
    saved with the add-on keeps as an ID property (a batch job need not register the add-on); on by
    default."""
    props = getattr(scene, "autoblend", None)
    if props is not None:
        return bool(props.check_agreement)
    saved = scene.get("autoblend")
    return True if saved is None else bool(saved.get("check_agreement", True))


def _check_budget(time_s):
    if not (isinstance(time_s, (int, float)) and np.isfinite(time_s) and time_s > 0):
        raise PipelineError(f"time budget must be a positive number of seconds, got {time_s!r}")


def _check_work(time_s, samples):
    """Exactly one of an equal-time budget and a fixed sample count; its text for the progress lines."""
    if samples is None:
        _check_budget(time_s)
        return f"{time_s:g} s"
    if time_s is not None:
        raise PipelineError(f"give a time budget ({time_s!r} s) or a sample count ({samples!r}), not both")
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 2):
        # Two: the agreement check renders Cycles in two halves.
        raise PipelineError(f"sample count must be a whole number of at least 2, got {samples!r}")
    return f"{samples} samples"


def check_camera(scene):
    """A clear error for a scene without an active camera (nothing can be rendered)."""
    if scene.camera is None:
        raise PipelineError(f"scene {scene.name!r} has no active camera")


def load_model_for(model_path, algorithms):
    """The model at ``model_path`` and the warnings of using it for the pair ``algorithms``.

    A model records the pair it was trained for (``metadata["algorithms"]``); one trained for another
    pair is refused with a ``PipelineError`` naming both pairs and the file.  A pair it does not
    fully record is used with a warning instead: models that predate the record or were built by
    hand have none, and a training set the panel fills names its A "external" (the Cycles renders it
    imports carry no algorithm name), so refusing those would refuse the panel's own models.
    """
    from .core.model import load_model

    path = pathlib.Path(model_path)
    if not path.is_file():
        raise PipelineError(f"model file not found: {path}; train one for {pair_label(algorithms)} (python -m "
                            f"trainer trainset --pair {trainer_pair(algorithms)} --out DATASET --model {path.name}) "
                            f"or choose another model file")
    try:
        model = load_model(path)
        recorded = model.algorithms()
    except (ValueError, KeyError, OSError) as err:
        raise PipelineError(f"cannot load model {path}: {err}") from err
    return model, _pair_warnings(path, recorded, algorithms)


# The name of A in a training set whose A renders were imported (trainer/service/job_types.py).
_EXTERNAL = "external"


def _pair_warnings(path, recorded, algorithms):
    expected = recorded_algorithms(algorithms)
    job = f"{pair_label(algorithms)} ({algorithms})"
    if recorded is None:
        return [f"model {path} does not record the algorithm pair it was trained for (metadata 'algorithms'): "
                f"used for {job} unchecked"]
    unknown_a = recorded["a"] == _EXTERNAL
    if recorded["b"] != expected["b"] or not (unknown_a or recorded["a"] == expected["a"]):
        raise PipelineError(
            f"model {path} was trained for {_recorded_label(recorded)}; this job renders {job}: choose that "
            f"pair, or train a model for this one (panel: Add this scene to training set, then Train model; "
            f"or python -m trainer trainset --pair {trainer_pair(algorithms)} --out DATASET --model MODEL.npz)")
    if unknown_a:
        return [f"model {path} names its algorithm A {_EXTERNAL!r} (Cycles renders the add-on imported, "
                f"with or without path guiding): used for {job} with A unchecked"]
    return []


def _recorded_label(recorded):
    """A recorded pair as the panel names it when it is one of the panel's, else by its two names."""
    names = f"{recorded['a']} + {recorded['b']}"
    for key in ALGORITHM_PAIRS:
        if recorded_algorithms(key) == {"a": recorded["a"], "b": recorded["b"]}:
            return f"{pair_label(key)} ({names})"
    return names


def _export(scene, package_dir, warnings=None):
    from .export import export_scene

    depsgraph = bpy.context.evaluated_depsgraph_get()
    if depsgraph.scene.original != scene:
        raise PipelineError(f"scene {scene.name!r} is not the window's scene "
                            f"({depsgraph.scene.original.name!r}): make it active first")
    return pathlib.Path(export_scene(scene, depsgraph, package_dir, warnings=warnings))


def _render_cycles(scene, out_exr, time_s, seed, guiding, variance=False, samples=None, progress=None):
    from .cycles import render_cycles

    return render_cycles(scene, out_exr, time_s=time_s, samples=samples, seed=seed, guiding=guiding,
                         variance=variance, progress=progress)


def _cycles_progress(report, span, message):
    """``render_cycles``' ``progress(share)`` as the job's ``report`` over ``span`` (None without one)."""
    if report is None:
        return None
    start, end = span
    return lambda share: report(start + (end - start) * share, f"{message}: {share:.0%}")


_PREDICT_ROWS = 1 << 16  # 1 << 18: the block's float32 codes took 4x longer to build


def _predict(model, features_path):
    """A, B (H, W, 3), weights (H, W) with 0.5 where a pixel has no feature information, valid mask,
    and ``{"a": var_a, "b": var_b}`` for the renders that have a variance."""
    from .core import codes
    from .core.blend import firefly_weights
    from .core.infer import predict_pixels

    with np.load(features_path, allow_pickle=False) as data:
        try:
            valid, a, b = (data[key] for key in ("valid", "a", "b"))
            stored = {"X": data["X"]} if "X" in data.files else {k: data[k] for k in ("codes8", "codes16")}
        except KeyError as err:
            raise PipelineError(f"{features_path}: missing array {err}; present: {', '.join(data.files)}")
        variances = {key: data[f"var_{key}"] for key in "ab" if f"var_{key}" in data.files}
    valid = valid.astype(bool)
    rows = len(next(iter(stored.values())))
    if rows != valid.size:
        raise PipelineError(f"{features_path}: {rows} feature rows for {valid.size} pixels")
    flat, weights = valid.ravel(), np.empty(valid.size, np.float32)
    # The forest reads the codes themselves (codes.code_model), a block of pixels at a time: a 1080p
    # frame's float32 matrix is 0.4 GB.
    reader = model if "X" in stored else codes.code_model(model)
    for start in range(0, valid.size, _PREDICT_ROWS):
        block = {key: array[start:start + _PREDICT_ROWS] for key, array in stored.items()}
        try:
            X = block["X"] if "X" in block else codes.code_matrix(model, block)
            weights[start:start + len(X)] = predict_pixels(reader, X, flat[start:start + len(X)])
        except ValueError as err:
            raise PipelineError(f"{features_path}: {err}") from None
    return a, b, firefly_weights(weights.reshape(valid.shape), a, b, valid), valid, variances


def _compare(a, b, variances, mitsuba_header):
    """The agreement check of the two renders (numpy only: it runs on a second thread): ``(result,
    its summary.json fields)``, or ``(None, why it was not run)``.

    Cycles' variance comes from its two halves (1 degree of freedom per pixel); Mitsuba's from its
    samples or SPPM iterations (their number less one); SPPM gets its bias allowance.
    """
    from .core import agreement

    b_dof = int(mitsuba_header.get("samples", 0)) - 1
    if set(variances) != {"a", "b"} or b_dof < 1:
        reason = (f"no variance in {', '.join(sorted({'a', 'b'} - set(variances)))}" if set(variances) != {"a", "b"}
                  else f"Mitsuba rendered {b_dof + 1} sample(s): its variance is unknown")
        return None, {"checked": False, "reason": reason}
    sppm = mitsuba_header.get("algorithm") == "sppm"
    rel_floor = agreement.SPPM_REL_FLOOR if sppm else agreement.REL_FLOOR
    result = agreement.compare(a, variances["a"], 1, b, variances["b"], b_dof, rel_floor=rel_floor)
    # SPPM's density estimate blurs over its radius, which only shrinks with iterations: at a few
    # iterations edges and caustics can differ beyond its bias allowance (1080p, 11 iterations: 0.8x in 1%).
    bias = f"SPPM's density-estimation bias after {b_dof + 1} iterations (it blurs edges and caustics)" if sppm else None
    return result, dict(result.to_json(), checked=True, a_dof=1, b_dof=b_dof, rel_floor=rel_floor,
                        message=result.message("Cycles", "Mitsuba", bias))


def _agreement_outputs(paths, a, compared, blended):
    """Write the check's map and preview; the ``agreement`` entry of ``summary.json``."""
    from .core import agreement

    result, entry = compared
    if result is None:
        return entry
    disagreement = result.map(a.shape)
    images.write_exr(paths["disagreement"], disagreement)
    # Preview: the blend in grey, the disagreeing regions in red.
    grey = np.nan_to_num(np.clip(blended @ agreement.LUMINANCE, 0.0, 1.0))[..., None] * 0.6
    images.write_png_preview(paths["disagreement_preview"], grey + disagreement[..., 2:3] * [0.4, 0.0, 0.0])
    return entry


def _mitsuba_budget(header, before, after, matched_to=None):
    unit = "iterations" if header.get("algorithm") == "sppm" else "samples"
    return budget.budget_record(header.get("budget_s"), header["time_s"], header["samples"], unit, before, after,
                                matched_to)


def _write_images(scene, paths, a, b, weights):
    """The EXRs and, beside each, its PNG: the renders through the scene's view transform, the
    weights as grey values w (0.5 where a pixel has no features, as the blend takes it)."""
    from .core.blend import blend

    blended = blend(weights, a, b)
    a, b = compositor.finite_inputs(a, b)  # the raw renders stay in cycles.exr / mitsuba.exr
    for key, image in (("a", a), ("b", b), ("weights", weights), ("blended", blended)):
        images.write_exr(paths[key], image)
    for key, image in (("a_preview", a), ("b_preview", b), ("preview", blended)):
        images.write_png_view(paths[key], image, scene)
    images.write_png_data(paths["weights_preview"], weights)
    return blended


def _summary(scene, time_s, samples, algorithms, model_path, cycles, mitsuba, a, b, weights, valid, blended, paths):
    return {
        "format": SUMMARY_FORMAT, "version": 1,
        "scene": scene.name, "blend_file": bpy.data.filepath,
        "time_s": None if time_s is None else float(time_s), "samples": None if samples is None else int(samples),
        "algorithms": algorithms, "model": str(model_path),
        "resolution": [int(weights.shape[1]), int(weights.shape[0])],
        "cycles": {k: v for k, v in cycles.items() if isinstance(v, (int, float, str, bool))},
        "mitsuba": mitsuba,
        "pixels": {"total": int(valid.size), "with_features": int(valid.sum()),
                   "fallback_0.5": int(valid.size - valid.sum()),
                   "non_finite_a": int((~np.isfinite(a)).any(axis=-1).sum()),
                   "non_finite_b": int((~np.isfinite(b)).any(axis=-1).sum()),
                   "non_finite_blended": int((~np.isfinite(blended)).any(axis=-1).sum())},
        "mean_weight": float(weights.mean()),
        "files": {key: path.name for key, path in paths.items()},
    }


def read_summary(path):
    """A render-and-blend job's ``summary.json``."""
    return json.loads(pathlib.Path(path).read_text("utf-8"))


def budget_lines(summary):
    """One line per algorithm of a summary: the time it took of its budget, its samples, and the CPU
    share other processes took meanwhile (for the panel and the batch job's output)."""
    lines = []
    for name, record in summary["budgets"].items():
        share = record["other_cpu_share"]
        took = (f"{record['spent_s']:.2f} s (fixed work)" if record["budget_s"] is None
                else f"{record['spent_s']:.2f} s of {record['budget_s']:g} s")
        lines.append(f"{name}: {took}, {record['samples']} "
                     f"{record['unit']}, other processes {'unknown' if share is None else f'{share:.0%}'} of the CPU")
    return lines


def _copy(source, target):
    """``source`` copied to ``target`` (atomically): the model beside the job's outputs, where the
    service may read it and where it says which model made them."""
    if pathlib.Path(source).resolve() != pathlib.Path(target).resolve():
        write_bytes(target, pathlib.Path(source).read_bytes())
    return target


def _write_json(path, data):
    write_text(path, json.dumps(data, indent=2, default=str))


# ------------------------------------------------------------------------------------------------
# Training set and training

# The reference of a training scene is a Mitsuba path render this many times the budget.
REFERENCE_FACTOR = 16


def add_to_training_set(scene, workdir, dataset_dir, time_s, service, progress=None, cancelled=None,
                        algorithms=DEFAULT_PAIR, seed=0, reference_time_s=None):
    progress = Progress(progress)
    steps = add_to_training_set_steps(scene, workdir, dataset_dir, time_s, service, algorithms, seed,
                                      reference_time_s, report=progress)
    return StepRunner(steps, progress, cancelled).run()


def add_to_training_set_steps(scene, workdir, dataset_dir, time_s, service, algorithms=DEFAULT_PAIR, seed=0,
                              reference_time_s=None, report=None):
    """Cycles renders A here; the service renders B and the reference and files all three.
    ``report``: the progress inside the Cycles render, as in ``render_and_blend_steps``."""
    guiding, integrator = pair_settings(algorithms)
    _check_budget(time_s)
    reference_time_s = REFERENCE_FACTOR * time_s if reference_time_s is None else reference_time_s
    _check_budget(reference_time_s)
    check_camera(scene)
    out = pathlib.Path(workdir)
    out.mkdir(parents=True, exist_ok=True)
    yield Step(0.02, f"exporting scene {scene.name!r}", False)
    package = _export(scene, out / FILES["package"])
    yield Step(0.05, f"Cycles render, {time_s:g} s", False)
    _render_cycles(scene, out / FILES["cycles"], time_s, seed, guiding,
                   progress=_cycles_progress(report, (0.05, 0.3), f"Cycles render, {time_s:g} s"))
    result = yield from follow_job(service, "dataset", {
        "package": service_path(service, package), "dataset": service_path(service, dataset_dir),
        "scene": scene_key(scene), "a_files": [service_path(service, out / FILES["cycles"])],
        "b": integrator, "budgets": [float(time_s)], "runs": 1,
        "reference_time_s": float(reference_time_s), "seed": int(seed)}, 0.3, 1.0)
    return result


def train_model(dataset_dir, model_out, service, progress=None, cancelled=None):
    return StepRunner(train_model_steps(dataset_dir, model_out, service), progress, cancelled).run()


def train_model_steps(dataset_dir, model_out, service):
    yield Step(0.0, f"training on {dataset_dir}", False)
    result = yield from follow_job(service, "train", {
        "dataset": service_path(service, dataset_dir), "out": service_path(service, model_out)}, 0.0, 1.0)
    return result


def scene_key(scene):
    """A file-name-safe dataset key for the scene: the .blend's name and the scene's."""
    stem = pathlib.Path(bpy.data.filepath).stem or "untitled"
    raw = f"{stem}-{scene.name}"
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in raw)

