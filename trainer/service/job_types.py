"""The service's job types: each one's parameters and the project function it calls.

Each ``_run_<type>(ctx, **params)`` is a thin adapter from a validated job to the trainer's own
functions (render dispatch, dataset assembly, train-and-save, features, blend); its result is
what ``GET /jobs/<id>`` shows.  docs/service.md documents every type and parameter.
"""

import collections
import contextlib
import gc
import pathlib
import re
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from addon.core import memory
from addon.core.scene_package import MAX_PIXELS
from trainer.algorithms import names
from trainer.data import assemble
from trainer.render.dispatch import render_package
from trainer.service.params import (MAX_DATASET_RENDERS, MAX_FEATURE_NAMES, MAX_SAMPLES, SEED_LIMIT,
                                    JobType, Param, ParamError, check_apart, relative, seconds, seed_param)
from trainer.service.runner import error_text

# ---- render ---------------------------------------------------------------------------------------

ALGORITHM_NAMES = names("mitsuba")


@contextlib.contextmanager
def _memory_returned():
    """Give the job's memory back to the system when it ends: the service lives on between jobs,
    and at 1920x1080 it still held 1.8 GB after the features job, while Blender loaded them."""
    try:
        yield
    finally:
        gc.collect()
        if "drjit" in sys.modules:
            sys.modules["drjit"].flush_malloc_cache()
        memory.trim()


def _run_render(ctx, package, algorithm, time_s, out, seed, spp_per_pass, samples, columns):
    progress = ctx.render_callback() if samples is None else ctx.work_callback(samples)
    with _memory_returned():
        return {"header": render_package(package, algorithm, time_s, seed, out, progress, spp_per_pass,
                                         samples, columns)}


# ---- dataset --------------------------------------------------------------------------------------

def _run_dataset(ctx, package, dataset, scene, a, b, a_files, budgets, runs, reference_time_s,
                 reference_algorithm, seed):
    """Render the reference and A, B x budgets x runs of one scene into the dataset layout.

    A's images are either rendered with algorithm ``a`` or, when ``a_files`` is given (the add-on's
    Cycles renders), copied from those files.  A render whose file is already there with the
    algorithm, budget and seed this job would use is kept (renders are written atomically, so it is
    complete): resubmitting an interrupted job resumes it (``trainer.data.assemble``).  The scene's
    index entry is written last and replaces any earlier entry of that scene, so the dataset lists
    the scene only once all its files exist.
    """
    from trainer.data import dataset as ds
    scene = scene or re.sub(r"[^A-Za-z0-9_.-]", "_", package.name)
    a_name = _external_algorithm(a_files) if a_files else a
    index = assemble.open_index(dataset, {"a": a_name, "b": b})
    steps = assemble.plan(scene, {"a": a, "b": b}, budgets, runs, reference_time_s, reference_algorithm, seed)
    copies = dict(zip([step.relative for step in steps if step.key == "a"], a_files or []))

    def out_path(step):
        ctx.confined(dataset / step.relative).parent.mkdir(parents=True, exist_ok=True)
        return ctx.confined(dataset / step.relative)  # a scene folder may be a symlink leading out

    def render(step, out, start, end):
        render_package(package, step.algorithm, step.time_s, step.seed, out,
                       ctx.render_callback(start, end, f"rendering {step.relative}"))

    result = assemble.assemble(
        steps, out_path, render, source=lambda step: copies.get(step.relative),
        copy=lambda source, out, step: _import_render(source, out, step.time_s, a_name),
        on_step=lambda step, start: ctx.progress(start, f"checking {step.relative}"))
    ctx.check_cancelled()
    index["scenes"][scene] = assemble.scene_entry(scene, budgets, runs, steps[0].relative)
    ds.write_json(ctx.confined(dataset / ds.INDEX), index)
    ds.Dataset.open(dataset)  # the index just written must load: fail the job now if it does not
    return {"scene": scene, "index": relative(dataset / ds.INDEX, ctx.workdir), **result}


EXTERNAL = "external"  # the name of pre-rendered A images whose header names no algorithm


def _external_algorithm(a_files):
    """The algorithm name the pre-rendered A files carry in their header (all the same)."""
    from trainer.data.exr import read_exr
    names = {str(read_exr(path).header.get("algorithm", EXTERNAL)) for path in a_files}
    if len(names) != 1:
        raise ValueError(f"a_files come from different algorithms {sorted(names)}: one A per dataset")
    return names.pop()


def _import_render(source, target, budget, algorithm):
    """Copy a pre-rendered A image into the dataset with the header the dataset needs.

    Blender's EXRs carry no ``render_time``: the budget the add-on rendered for is written instead.
    """
    from trainer.data.exr import read_exr, write_exr
    image = read_exr(source)
    header = {**image.header, "algorithm": algorithm, "source": str(source)}
    header.setdefault("render_time", float(budget))
    write_exr(target, image.channels, header)


# ---- train ----------------------------------------------------------------------------------------

TRAIN_POLL_S = 0.1   # how often a train job looks for a cancel while its child process trains


def _run_train(ctx, dataset, out, max_pixels_per_capture, seed):
    """The same training as ``python -m trainer train``: every scene of the dataset.

    The training runs in a child process (``_train_child``) that reports each image it reads; the
    job polls for a cancel every ``TRAIN_POLL_S`` and ends the child at once, so a cancel takes
    effect in every phase, the forest fit included (scikit-learn's fit cannot be interrupted)."""
    import multiprocessing
    spawn = multiprocessing.get_context("spawn")   # no fork of the service's threads
    receive, send = spawn.Pipe(duplex=False)
    child = spawn.Process(target=_train_child, args=(send, str(dataset), str(out), max_pixels_per_capture, seed,
                                                     relative(dataset, ctx.workdir)),
                          name="autoblend-train", daemon=True)
    child.start()
    send.close()
    try:
        while True:
            while not receive.poll(TRAIN_POLL_S):
                ctx.check_cancelled()
                if not child.is_alive() and not receive.poll():
                    raise RuntimeError(f"the training process for {dataset} ended (exit {child.exitcode}) "
                                       "without a model")
            kind, payload = receive.recv()
            if kind == "error":
                raise payload
            if kind == "reading":   # every image read is a point where a cancel takes effect
                ctx.progress(0.05, f"reading {relative(pathlib.Path(payload), ctx.workdir)}")
            elif kind == "training":
                ctx.progress(0.1, f"training on {payload} scene(s)")
            else:
                record = payload
                break
    finally:
        if child.is_alive():
            child.terminate()
        child.join()
        receive.close()
    return {"features": record["feature_columns"], "scenes": record["scenes"]}


def _train_child(send, dataset, out, max_pixels_per_capture, seed, label):
    """The train job's child process: trains and saves the model (``train_and_save``; the file is
    written atomically, so a child ended by a cancel leaves none), sending ("reading", path) per
    image, ("training", scene count), then ("done", metadata) or ("error", exception)."""
    from trainer.learn.train import train_and_save
    try:
        record = train_and_save(dataset, out, max_pixels_per_capture, seed, metadata={"dataset": label},
                                on_read=lambda path: send.send(("reading", str(path))),
                                on_train=lambda count: send.send(("training", count)))
        send.send(("done", record))
    except Exception as err:  # the job reports it; a child must not die with a traceback
        try:
            send.send(("error", err))
        except Exception:   # an exception that does not pickle: its message still does
            send.send(("error", RuntimeError(error_text(err))))


# ---- features and blend ---------------------------------------------------------------------------

def _features_of(image_a, image_b, names=None):
    """(feature matrix, valid mask, column names) from both renders' contributions; only the
    columns in ``names`` are computed, block by block (all columns with energy when None)."""
    from addon.core.features import model_features, path_features, used_columns
    renders = (image_a.channels, image_b.channels)
    names = used_columns(path_features(*renders)[0]) if names is None else list(names)
    X, valid = model_features(renders, names)
    return X, valid, names


def _feature_codes(image_a, image_b, model):
    """(codes arrays, valid mask, column names) of the model's columns, computed and encoded one
    block of image rows at a time (``addon.core.codes.Encoder``)."""
    from addon.core import codes
    from addon.core.features import feature_blocks
    height, width = image_a.channels["R"].shape
    encoder, valid = codes.Encoder(model, height * width), np.zeros(height * width, bool)
    # A block is encoded on a second thread while the next one's features are computed (numpy's
    # searchsorted releases the GIL): 1920x1080, the two steps 3.8 s, overlapped 2.5 s.  At most two blocks wait.
    with ThreadPoolExecutor(1) as pool:
        pending = collections.deque()
        for rows, X, mask in feature_blocks((image_a.channels, image_b.channels), model.feature_names):
            pending.append(pool.submit(encoder.put, rows.start * width, X))
            valid[rows.start * width:rows.stop * width] = mask
            while len(pending) > 2:
                pending.popleft().result()
        for job in pending:
            job.result()
    return encoder.arrays, valid.reshape(height, width), list(model.feature_names)


def _run_features(ctx, a, b, out, feature_names, model):
    """The add-on's inference input: it runs the forest itself with numpy (addon/core/infer.py)."""
    with _memory_returned():
        return _features_file(ctx, a, b, out, feature_names, model)


def _features_file(ctx, a, b, out, feature_names, model):
    from addon.core.model import load_model
    from addon.core.paths import VARIANCE_PREFIX
    from trainer.learn.apply import read_pair
    from trainer.data.exr import rgb
    forest = None if model is None else load_model(model)
    if forest is not None and feature_names is not None and list(feature_names) != list(forest.feature_names):
        raise ParamError("feature_names", f"differ from the columns of model {relative(model, ctx.workdir)!r}; "
                                          "give one or the other")
    image_a, image_b = read_pair(a, b)
    if forest is None:
        X, valid, names = _features_of(image_a, image_b, feature_names)
        matrix = {"X": X}
    else:   # the model's threshold codes, block by block: a quarter of the size, the same weights
        matrix, valid, names = _feature_codes(image_a, image_b, forest)
    ctx.progress(0.8, "writing features")
    # Each render's variance.R/G/B when it has them: the add-on's agreement check needs both.
    variances = {f"var_{key}": rgb(image, VARIANCE_PREFIX) for key, image in (("a", image_a), ("b", image_b))
                 if f"{VARIANCE_PREFIX}R" in image.channels}
    _save_npz(out, dict(valid=valid, feature_names=np.array(names, dtype=np.str_), a=rgb(image_a), b=rgb(image_b),
                        **matrix, **variances), deflate=("valid", "codes8"))
    return {"pixels": int(valid.size), "valid_pixels": int(valid.sum()), "feature_names": names}


def _save_npz(path, arrays, deflate=()):
    """``np.savez``'s file, written atomically, with the members in ``deflate`` zlib-compressed
    (level 1): the one-byte codes are mostly zeros (1920x1080: 110 MB -> 14 MB in 0.6 s), where the
    float32 renders would shrink by a tenth for 0.8 s each."""
    from addon.core.atomic import atomic_path
    with atomic_path(path, suffix=".npz") as tmp, \
            zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, allowZip64=True, compresslevel=1) as archive:
        for name, array in arrays.items():
            member = f"{name}.npy" if name in deflate else zipfile.ZipInfo(f"{name}.npy")  # ZipInfo: stored
            with archive.open(member, "w", force_zip64=True) as stream:
                np.lib.format.write_array(stream, np.asanyarray(array), allow_pickle=False)


def _run_blend(ctx, a, b, model, out, weights):
    from trainer.learn.apply import blend_files
    labels = {key: relative(path, ctx.workdir) for key, path in (("a", a), ("b", b), ("model", model))}
    w, valid = blend_files(a, b, model, out, weights, labels, ctx.progress)
    return {"valid_pixels": int(valid.sum()), "mean_weight": float(w.mean())}


def _check_dataset_params(params, workdir):
    renders = len(params["budgets"]) * params["runs"]
    if renders > MAX_DATASET_RENDERS:
        raise ParamError("runs", f"{len(params['budgets'])} budget(s) x {params['runs']} run(s) = {renders} "
                                 f"render pairs, more than the limit of {MAX_DATASET_RENDERS} per job")
    if params["seed"] + 2 * renders >= SEED_LIMIT:
        raise ParamError("seed", f"{params['seed']} + the {2 * renders} derived seeds would reach 2^31")
    check_apart(params, workdir, ("package",), ("dataset",))
    folders = [f"{budget:g}" for budget in params["budgets"]]
    if len(set(folders)) != len(folders):
        raise ParamError("budgets", f"must be distinct, got {params['budgets']}")
    if params["a"] == params["b"] and not params["a_files"]:
        raise ParamError("b", f"A and B are both {params['a']!r}: blending needs two different algorithms")
    expected = len(params["budgets"]) * params["runs"]
    if params["a_files"] and len(params["a_files"]) != expected:
        raise ParamError("a_files", f"needs one file per budget and run ({expected}), "
                                    f"got {len(params['a_files'])}")


def _check_render_params(params, workdir):
    if params["columns"] is not None:
        from addon.core.features import render_columns
        try:
            render_columns(params["columns"])
        except ValueError as err:
            raise ParamError("columns", str(err)) from None
    if (params["time_s"] is None) == (params["samples"] is None):
        raise ParamError("time_s", "give either a time budget (time_s) or a fixed amount of work (samples)"
                         if params["time_s"] is None else "and samples are both given: give one of them")
    if params["spp_per_pass"] is not None and params["algorithm"] != "path":
        raise ParamError("spp_per_pass", f"only the path tracer takes it, not {params['algorithm']!r}")
    if params["spp_per_pass"] is not None and params["samples"] is not None \
            and params["samples"] % params["spp_per_pass"]:
        raise ParamError("samples", f"{params['samples']} is not a whole number of passes of "
                                    f"spp_per_pass = {params['spp_per_pass']}")
    check_apart(params, workdir, ("package",), ("out",))


def _check_blend_params(params, workdir):
    if params["out"] == params["weights"]:
        raise ParamError("weights", f"must differ from 'out' ({params['out']!r})")
    check_apart(params, workdir, ("a", "b", "model"), ("out", "weights"))


def _check_features_params(params, workdir):
    check_apart(params, workdir, ("a", "b"), ("out",))



JOB_TYPES = {job_type.name: job_type for job_type in (
    JobType("render", "render a scene package with one algorithm for a wall-clock budget or a fixed "
                      "number of samples -> EXR", (
        Param("package", "package", "scene package directory (addon/core/SCENE_PACKAGE.md)"),
        Param("algorithm", "choice", "Mitsuba algorithm", choices=ALGORITHM_NAMES),
        seconds("time_s", "render time budget in seconds, scene loading included, kernels compiled "
                          "afresh excluded; or give samples", default=None),
        Param("samples", "int", "fixed work instead of time_s: samples per pixel (path), iterations (sppm)",
              None, minimum=1, maximum=MAX_SAMPLES),
        Param("out", "out", "EXR file to write", suffix=".exr"),
        seed_param("seed of the render"),
        Param("spp_per_pass", "int", "samples per pixel of one progressive pass (default: renderer's)",
              None, minimum=1),
        Param("columns", "strs", "feature names the render is for (a model's feature_names): a reduced "
                                 "render, luminance of those classes and agg.* only, every other class "
                                 "in class.rest (default: every class, R/G/B)", None,
              max_items=MAX_FEATURE_NAMES),
    ), _run_render, _check_render_params),
    JobType("dataset", "add a scene to a training set: reference + A, B x budgets x runs", (
        Param("package", "package", "scene package directory"),
        Param("dataset", "outdir", "dataset directory (docs/dataset.md); created if missing"),
        Param("scene", "name", "the scene's name in the dataset (default: the package folder's)", None),
        Param("a", "choice", "algorithm A (ignored when a_files is given)", "path", choices=ALGORITHM_NAMES),
        Param("b", "choice", "algorithm B", "sppm", choices=ALGORITHM_NAMES),
        Param("a_files", "files", "pre-rendered A EXRs (e.g. Cycles), one per budget and run, "
                                  "budget-major order", None, max_items=MAX_DATASET_RENDERS),
        seconds("budgets", "render time budgets in seconds", "numbers", MAX_DATASET_RENDERS),
        Param("runs", "int", "independent runs per budget", 1, minimum=1, maximum=MAX_DATASET_RENDERS),
        seconds("reference_time_s", "render time of the reference"),
        Param("reference_algorithm", "choice", "algorithm of the reference", "path", choices=ALGORITHM_NAMES),
        seed_param("base seed; every render of the dataset gets its own seed derived from it"),
    ), _run_dataset, _check_dataset_params),
    JobType("train", "train a blend forest on a dataset -> model file", (
        Param("dataset", "dir", "dataset directory"),
        Param("out", "out", "model file to write", suffix=".npz"),
        Param("max_pixels_per_capture", "int", "pixels sampled from each (scene, budget, run)", 4096,
              minimum=1, maximum=MAX_PIXELS),
        seed_param("seed of the pixel sampling and of the forest"),
    ), _run_train),
    JobType("blend", "blend two renders with a model -> blended EXR + weight EXR", (
        Param("a", "file", "EXR of algorithm A (weight 1 = all A)"),
        Param("b", "file", "EXR of algorithm B"),
        Param("model", "file", "model file (addon/core/model.py)"),
        Param("out", "out", "blended EXR to write", suffix=".exr"),
        Param("weights", "out", "weight EXR to write (channel 'weight')", suffix=".exr"),
    ), _run_blend, _check_blend_params),
    JobType("features", "path features of two renders -> .npz for the add-on's own inference", (
        Param("a", "file", "EXR of algorithm A"),
        Param("b", "file", "EXR of algorithm B"),
        Param("out", "out", ".npz file to write (loads with allow_pickle=False)", suffix=".npz"),
        Param("feature_names", "strs", "column order, e.g. the model's feature_names "
                                       "(default: the model's, else every column carrying energy)", None,
              max_items=MAX_FEATURE_NAMES),
        Param("model", "file", "model file: write its threshold codes (codes8/codes16, addon/core/codes.py: "
                               "a quarter of the size, the same weights from that model) instead of X", None),
    ), _run_features, _check_features_params),
)}
