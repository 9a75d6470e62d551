"""Equal-time rendering: progressive passes with fresh seeds until a wall-clock budget is spent.

``render`` loads a scene package, runs one ``Algorithm`` (``ALGORITHMS``) pass by pass and writes
its channels (``R/G/B``, ``class.<C>.R/G/B``, ``variance.R/G/B``) to one EXR, atomically.  The
first pass includes the one-off kernel compilation: its excess over the second pass is reported
as ``compile_s`` and not charged to the budget.  A further pass starts only while the time spent
plus half the last pass stays within the budget, so the overrun is at most about half a pass.
"""

import importlib
import itertools
import pathlib
import time

import mitsuba as mi

from trainer.exr import write_exr
from trainer.mitsuba.scene import load_scene
from trainer.mitsuba.tagged_path import TaggedPath
from trainer.progress import progress as progress_bar
from trainer.versions import algorithm_version

# name -> class, or "module:Class" imported on first use (SPPM is heavy and optional here).
ALGORITHMS = {"path": TaggedPath, "sppm": "trainer.mitsuba.sppm:SPPM"}
# Rendered by LuxCore in a child process (trainer/luxcore/render.py), not by an Algorithm here.
LUXCORE = ("lux_bdpt", "lux_mlt", "lux_vcm")


def algorithm_class(name):
    """The Algorithm class registered under ``name``."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}")
    entry = ALGORITHMS[name]
    if isinstance(entry, str):
        module, cls = entry.split(":")
        entry = getattr(importlib.import_module(module), cls)
    return entry


def run_for(algo, time_s, progress=None):
    """Step ``algo`` for ``time_s`` seconds of rendering; return (time_s spent, compile_s).

    ``progress(spent_s, budget_s, samples)`` is called after every pass.
    """
    if not time_s > 0:
        raise ValueError(f"time budget must be > 0 s, got {time_s}")
    durations = []
    for _ in progress_bar(itertools.count(), desc=f"{algo.name} {time_s:g}s"):
        start = time.perf_counter()
        algo.step()
        durations.append(time.perf_counter() - start)
        compile_s = max(durations[0] - durations[1], 0.0) if len(durations) > 1 else 0.0
        spent = sum(durations) - compile_s
        if progress is not None:
            progress(spent, time_s, algo.samples)
        # The first pass alone cannot tell compilation from rendering: always run a second.
        if len(durations) > 1 and spent + 0.5 * durations[-1] > time_s:
            return spent, compile_s


def run_passes(algo, passes, progress=None):
    """Step ``algo`` exactly ``passes`` times (a fixed amount of work); return the time spent.

    ``progress(spent_s, None, samples)`` is called after every pass (there is no time budget).
    """
    start = time.perf_counter()
    for _ in progress_bar(range(int(passes)), desc=f"{algo.name} {int(passes)} passes"):
        algo.step()
        if progress is not None:
            progress(time.perf_counter() - start, None, algo.samples)
    return time.perf_counter() - start


def render(package_dir, algorithm, time_s, seed, out_exr, progress=None, passes=None, **opts):
    """Render a scene package for ``time_s`` seconds and write ``out_exr``; return the header.

    ``passes`` instead of ``time_s`` (which is then None) renders a fixed amount of work, the same
    samples on every machine (what the tests compare); the header then has ``budget_passes`` and a
    ``compile_s`` of 0 (the compilation is inside ``time_s``).  LuxCore algorithms (``LUXCORE``) are
    handed to ``trainer.luxcore.render`` (same file layout; there ``spp=`` is the fixed work).
    """
    if algorithm in LUXCORE:
        from trainer.luxcore.render import render as render_luxcore
        return render_luxcore(package_dir, algorithm, time_s, seed, out_exr, progress, **opts)
    if (time_s is None) == (passes is None):
        raise ValueError(f"give a time budget or a pass count, not both or neither (time_s={time_s}, "
                         f"passes={passes})")
    if passes is not None and not int(passes) >= 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    package_dir = pathlib.Path(package_dir)
    loaded = load_scene(package_dir)
    algo = algorithm_class(algorithm)(loaded, int(seed), **opts)
    if passes is None:
        spent, compile_s = run_for(algo, float(time_s), progress)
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
        "render_time": spent,          # the name trainer/dataset.py reads
        "compile_s": compile_s,
        "samples": int(algo.samples),
        "seed": int(seed),
        "resolution": f"{width}x{height}",
        "scene": str(package_dir.resolve()),
        "mitsuba_version": mi.__version__,
        "options": ", ".join(f"{k}={v}" for k, v in sorted(opts.items())),
    }
    write_exr(out_exr, algo.result(), header)
    return header


def render_cli(args):
    """``python -m trainer render``: args.scene, algorithm, time, seed, out, spp_per_pass."""
    opts = {"spp_per_pass": args.spp_per_pass} if args.algorithm == "path" else {}
    header = render(args.scene, args.algorithm, args.time, args.seed, args.out, **opts)
    print(f"{args.out}: {header['algorithm']} {header['samples']} samples in "
          f"{header['time_s']:.3f} s (+{header['compile_s']:.3f} s compile)")
    return 0
