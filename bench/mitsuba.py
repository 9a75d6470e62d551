"""Benchmark figures of the Mitsuba side (``python -m trainer bench``).

- ``tagged_overhead_vs_path``: time per sample of the tagged path tracer over Mitsuba's built-in
  ``path`` at equal settings (same scene, spp, max_depth), passes interleaved in one run; the
  ratio of the fastest passes, because other renders on the shared cores only ever add time
  (medians swung between 1.2 and 2.2 from one call to the next under load).
- ``class_sum_rel_err``: worst |sum of class images - RGB| / max(RGB) on the glass scene
  (``bench_sppm.complementary_scene``: glass ball, mirror, small bright light).
- ``jit_compile_s``: the first pass's excess over the second (kernel compilation; a warm Dr.Jit
  disk cache under $HOME makes it small).
- ``budget_overrun``: worst (time spent - budget) / budget over a few budgets >= 1 s.
- SPPM figures (``sppm_over_path_err_caustic``, ``path_over_sppm_err_specular``, ...) come from
  ``bench.sppm.run``.
Timings on the shared 2-core machine are noisy: read them as indications.
"""

import statistics
import sys
import tempfile
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from addon.core import paths
from addon.core import scene_package as sp
from bench import sppm as bench_sppm
from bench.sppm import complementary_scene
from trainer.render.equal_time import run_for
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.tagged_path import TaggedPath

SETTINGS = {True: {"res": 32, "spp": 16, "repeats": 5, "budgets": (1.0,)},
            False: {"res": 64, "spp": 32, "repeats": 9, "budgets": (1.0, 2.0, 4.0)}}


def _glass_scene(folder, res):
    """The SPPM bench's box with glass ball, mirror and small light: many S and D classes."""
    package, meshes = complementary_scene(res)
    sp.write_package(folder, package, meshes)
    return load_scene(folder)


def _overhead(loaded, spp, repeats):
    """Fastest pass, tagged over built-in path, interleaved so load hits both alike."""
    tagged = TaggedPath(loaded, 0, spp_per_pass=spp)
    builtin = mi.load_dict({"type": "path", "max_depth": loaded.max_depth})
    first = time.perf_counter()
    tagged.step()
    compile_tagged = time.perf_counter() - first
    np.asarray(mi.render(loaded.mi_scene, integrator=builtin, spp=spp, seed=0))
    t_tagged, t_path = [], []
    for i in range(repeats):
        start = time.perf_counter()
        tagged.step()
        t_tagged.append(time.perf_counter() - start)
        start = time.perf_counter()
        image = mi.render(loaded.mi_scene, integrator=builtin, spp=spp, seed=i + 1)
        dr.eval(image)
        dr.sync_thread()
        t_path.append(time.perf_counter() - start)
    ratio = min(t_tagged) / min(t_path)
    return ratio, compile_tagged - statistics.median(t_tagged), tagged.result()


def _class_sum_error(result):
    names = {k.split(".")[1] for k in result if k.startswith(paths.CLASS_PREFIX)}
    worst = 0.0
    for c in "RGB":
        total = sum(result[paths.class_channel(n, c)].astype(np.float64) for n in names)
        scale = max(float(np.abs(result[c]).max()), 1e-30)
        worst = max(worst, float(np.abs(total - result[c]).max()) / scale)
    return worst


def _budget_overrun(loaded, budgets):
    worst = -np.inf
    for budget in budgets:
        spent, _ = run_for(TaggedPath(loaded, 1, spp_per_pass=4), budget)
        worst = max(worst, (spent - budget) / budget)
    return worst


def run(quick=False):
    cfg = SETTINGS[bool(quick)]
    with tempfile.TemporaryDirectory() as folder:
        loaded = _glass_scene(f"{folder}/glass", cfg["res"])
        ratio, compile_s, result = _overhead(loaded, cfg["spp"], cfg["repeats"])
        overrun = _budget_overrun(loaded, cfg["budgets"])
    print(f"tagged path / Mitsuba path time per sample: {ratio:.2f} "
          f"({cfg['res']}x{cfg['res']}, {cfg['spp']} spp per pass)", file=sys.stderr)
    figures = [
        {"name": "tagged_overhead_vs_path", "value": ratio, "unit": "time ratio"},
        {"name": "class_sum_rel_err", "value": _class_sum_error(result), "unit": "relative"},
        {"name": "jit_compile_s", "value": max(compile_s, 0.0), "unit": "s"},
        {"name": "budget_overrun", "value": overrun, "unit": "relative"},
    ]
    return figures + bench_sppm.run(quick=quick)

