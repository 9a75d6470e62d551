"""Render a scene package with one algorithm of ``trainer/algorithms.py`` into one EXR.

``render`` loads the package, runs the Mitsuba ``Algorithm`` pass by pass (``trainer.render.equal_time``)
and writes its channels (``R/G/B``, ``class.<C>.R/G/B``, ``variance.R/G/B``) to one EXR, atomically;
LuxCore algorithms go to ``trainer.render.luxcore.render`` (a child process, same file layout).
Mitsuba is imported only when a Mitsuba algorithm renders.
"""

import importlib
import pathlib
import time

from trainer.algorithms import ALGORITHMS, algorithm_version, names


def algorithm_class(name):
    """The Mitsuba ``Algorithm`` class of ``name`` (``trainer/algorithms.py``'s implementation)."""
    if name not in names("mitsuba"):
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(names('mitsuba'))}")
    module, cls = ALGORITHMS[name].implementation.split(":")
    return getattr(importlib.import_module(module), cls)


def render(package_dir, algorithm, time_s, seed, out_exr, progress=None, passes=None, **opts):
    """Render a scene package for ``time_s`` seconds and write ``out_exr``; return the header.

    ``passes`` instead of ``time_s`` (which is then None) renders a fixed amount of work, the same
    samples on every machine (what the tests compare); the header then has ``budget_passes`` and a
    ``compile_s`` of 0 (the compilation is inside ``time_s``).  With a budget, ``time_s`` runs from
    before the scene is loaded, less the kernels compiled afresh (``compile_s``, equal_time.py).  LuxCore algorithms are
    handed to ``trainer.render.luxcore.render`` (same file layout; there ``spp=`` is the fixed work).
    """
    if algorithm in names("luxcore"):
        from trainer.render.luxcore.render import render as render_luxcore
        return render_luxcore(package_dir, algorithm, time_s, seed, out_exr, progress, **opts)
    if (time_s is None) == (passes is None):
        raise ValueError(f"give a time budget or a pass count, not both or neither (time_s={time_s}, "
                         f"passes={passes})")
    if passes is not None and not int(passes) >= 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    start = time.perf_counter()   # loading and setting up count against the budget
    import mitsuba as mi

    from trainer.data.exr import write_exr
    from trainer.render.equal_time import CompileClock, run_for, run_passes
    from trainer.render.mitsuba.scene import load_scene
    clock = CompileClock() if passes is None else None
    package_dir = pathlib.Path(package_dir)
    loaded = load_scene(package_dir)
    algo = algorithm_class(algorithm)(loaded, int(seed), **opts)
    if passes is None:
        spent, compile_s = run_for(algo, float(time_s), progress, start, clock)
        budget = {"budget_s": float(time_s)}
    else:
        spent, compile_s = run_passes(algo, passes, progress), 0.0
        budget = {"budget_passes": int(passes)}
    width, height = loaded.resolution
    header = {
        "algorithm": algorithm,
        "algorithm_version": algorithm_version(algorithm),
        **budget,
        "time_s": spent,
        "render_time": spent,          # the name trainer/data/dataset.py reads
        "compile_s": compile_s,
        "samples": int(algo.samples),
        "seed": int(seed),
        "resolution": f"{width}x{height}",
        "scene": str(package_dir.resolve()),
        "mitsuba_version": mi.__version__,
        "options": ", ".join(f"{k}={v}" for k, v in sorted(opts.items()) if k != "columns"),
    }
    if opts.get("columns") is not None:
        header["reduced_columns"] = len(opts["columns"])
    write_exr(out_exr, algo.result(), header)
    return header


def render_cli(args):
    """``python -m trainer render``: args.scene, algorithm, time, seed, out, spp_per_pass."""
    opts = {"spp_per_pass": args.spp_per_pass} if args.algorithm == "path" else {}
    header = render(args.scene, args.algorithm, args.time, args.seed, args.out, **opts)
    print(f"{args.out}: {header['algorithm']} {header['samples']} samples in "
          f"{header['time_s']:.3f} s (+{header['compile_s']:.3f} s compile)")
    return 0


# The path tracer's samples per pass when a job gives none (``TaggedPath``'s default).
PATH_SPP_PER_PASS = 4


def render_package(package, algorithm, time_s, seed, out, progress=None, spp_per_pass=None, samples=None,
                   columns=None):
    """``render`` with the work given as the service and the training sets give it: its header.

    ``time_s`` is an equal-time budget; ``samples`` instead is a fixed amount of work, the same image
    on every machine: that many samples per pixel for the path tracer (passes of ``spp_per_pass``,
    by default the largest divisor of ``samples`` up to ``PATH_SPP_PER_PASS``), that many iterations
    for SPPM (one camera sample per pixel each).  ``columns`` (a model's feature names) makes it a
    reduced render (trainer/render/columns.py).
    """
    passes = None
    if samples is not None and algorithm == "path":
        spp_per_pass = spp_per_pass or max(d for d in range(1, PATH_SPP_PER_PASS + 1) if samples % d == 0)
        passes = samples // spp_per_pass
    elif samples is not None:
        passes = samples
    options = {} if spp_per_pass is None else {"spp_per_pass": spp_per_pass}
    if columns is not None:
        options["columns"] = list(columns)
    return render(package, algorithm, time_s, seed, out, progress=progress, passes=passes, **options)
