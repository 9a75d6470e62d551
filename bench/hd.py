"""Benchmark figures of a production frame (#12): the batch job (``addon/batch.py``, the path an
artist's headless job takes) on a bundled scene at 1920x1080 and 1280x720, with equal-time budgets.

- ``hd_compile_s_first``: the Mitsuba render's ``compile_s`` with an empty Dr.Jit kernel cache (a
  fresh ``$HOME``: what a new machine pays once); ``hd_compile_s_cached``: the same job again;
  ``hd_compile_s_other_resolution``: the same scene at 1280x720 with that cache (the first 720p job);
- ``hd_features_over_exrs_720p``: that job's ``features.npz`` over its two renders' EXRs (target <= 1);
- ``hd_peak_rss_bytes_1080p``: peak resident memory of the whole job, summed over its process tree
  (Blender, the service and its children), sampled every 0.2 s, at 1920x1080, T = ``T_1080P``;
- ``hd_wall_over_2T_1080p``: the job's wall time over 2T (the target ends within 2T + 15 s: 1.25 at
  T = 30 s); ``hd_cycles_over_T_1080p``, ``hd_mitsuba_over_T_1080p``: each algorithm's time over T;
  ``hd_mitsuba_over_cycles_1080p``: the pair's equal time (Mitsuba is given Cycles' time when Cycles,
  which renders whole samples, stops more than max(5%, 1 s) short: addon/core/budget.py);
- ``hd_sppm_iterations_per_min_1080p``: SPPM iterations per minute of its budget;
- ``hd_blend_over_average_720p_<scene>``, ``hd_blend_over_best_720p_<scene>``: relMSE of the blend
  over that of the average of A and B, and over the better of A and B (each given T, not 2T), at
  1280x720 with T = ``T_720P``, for each of ``SCENES_720P``, against a Mitsuba path-traced
  reference of the job's own scene package (``reference``: ``REFERENCE_SPP`` samples in
  ``REFERENCE_RUNS`` runs, the image only, cached under ``bench-out/hd-reference``; the reference's
  own noise is subtracted); ``hd_blend_over_average_720p`` and ``hd_blend_over_best_720p``: their
  medians;
- ``hd_blend_over_better_2T_720p_<scene>``: the blend's relMSE over that of the better of A and B
  given 2T (a second job at 2T, its A and B), and ``hd_scenes_blend_lt_better_2T_720p``: on how many
  of the scenes the blend beats it (the target: 2 of 3).

Quick runs render 320x180 and 256x144 with short budgets: they check the suite, not the targets.
"""

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENE = ROOT / "blend_files" / "caustic_sphere.blend"
SCENES_720P = ("caustic_sphere", "mixed", "window_envmap")
T_1080P, T_720P = 30.0, 60.0
REFERENCE_SPP, REFERENCE_RUNS = 256, 2
REFERENCE_SPP_PER_PASS = 16
REFERENCE_CACHE = ROOT / "bench-out" / "hd-reference"
QUICK = {"1080p": ("320x180", 4.0), "720p": ("256x144", 4.0), "reference_spp": 64}
FULL = {"1080p": ("1920x1080", T_1080P), "720p": ("1280x720", T_720P), "reference_spp": REFERENCE_SPP}
_PAGE = os.sysconf("SC_PAGE_SIZE")


def _processes():
    """{pid: (parent pid, resident bytes)} of every process readable in /proc."""
    table = {}
    for entry in pathlib.Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            resident = int((entry / "statm").read_text().split()[1]) * _PAGE
        except (OSError, IndexError, ValueError):
            continue   # the process ended while we looked
        table[int(entry.name)] = (int(stat[stat.rindex(")") + 2:].split()[1]), resident)
    return table


def tree_rss(root):
    """Resident bytes of ``root`` and all of its descendants now."""
    table, total, stack = _processes(), 0, [root]
    children = {}
    for pid, (parent, _) in table.items():
        children.setdefault(parent, []).append(pid)
    while stack:
        pid = stack.pop()
        total += table.get(pid, (0, 0))[1]
        stack += children.get(pid, [])
    return total


def run_job(resolution, time_s, out, home=None, scene=SCENE):
    """The batch job on ``scene`` at ``resolution`` for ``time_s`` per algorithm: (wall s, peak tree
    RSS, summary)."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(ROOT / ".blender-user"))
    if home is not None:
        env["HOME"] = str(home)
    command = [sys.executable, str(ROOT / "addon" / "batch.py"), str(scene), "--resolution", resolution,
               "--time", str(time_s), "--out", str(out)]
    start, peak = time.perf_counter(), 0
    with open(pathlib.Path(out).parent / f"{pathlib.Path(out).name}.log", "w") as log:
        job = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        while job.poll() is None:
            peak = max(peak, tree_rss(job.pid))
            time.sleep(0.2)
    wall = time.perf_counter() - start
    if job.returncode != 0:
        raise RuntimeError(f"batch job {' '.join(command)} failed with exit {job.returncode}; see {log.name}")
    return wall, peak, json.loads((pathlib.Path(out) / "summary.json").read_text())


def reference(package, spp, runs=REFERENCE_RUNS, cache=REFERENCE_CACHE):
    """(H x W x 3 mean image, variance of that mean) of ``runs`` independent tagged path-traced
    renders of ``package``, ``spp`` samples in all, cached by the package's files and the code.

    A reduced render with no columns (only ``class.rest``): at 720p every class in float64 would
    take gigabytes, and a reference needs only the image."""
    import hashlib
    from addon.core.atomic import atomic_path
    from trainer.render.mitsuba.scene import load_scene
    from trainer.render.mitsuba.tagged_path import TaggedPath
    digest = hashlib.sha256(f"{spp} {runs} {REFERENCE_SPP_PER_PASS}".encode())
    code = ROOT / "trainer" / "render" / "mitsuba"
    for path in sorted(p for p in pathlib.Path(package).rglob("*") if p.is_file()) + sorted(code.glob("*.py")):
        digest.update(path.name.encode() + path.read_bytes())
    path = pathlib.Path(cache) / f"{digest.hexdigest()[:16]}.npz"
    if path.exists():
        with np.load(path) as stored:
            return stored["mean"], stored["variance"]
    loaded, images = load_scene(package), []
    for run in range(runs):
        tracer = TaggedPath(loaded, 7777 + run, spp_per_pass=REFERENCE_SPP_PER_PASS, columns=[])
        for _ in range(max(spp // (runs * REFERENCE_SPP_PER_PASS), 1)):
            tracer.step()
        result = tracer.result()
        images.append(np.stack([result[c] for c in "RGB"], axis=-1).astype(np.float64))
    mean, variance = np.mean(images, axis=0), np.var(images, axis=0, ddof=1) / runs
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as partial:
        np.savez(partial, mean=mean, variance=variance)
    return mean, variance


def blend_errors(out, reference_spp):
    """relMSE of A, B, their average and the blend against a reference of the job's package."""
    from bench.sppm import rel_mse
    from trainer.data.exr import read_exr, rgb
    image, variance = reference(pathlib.Path(out) / "package", reference_spp)
    a, b, blended = (rgb(read_exr(pathlib.Path(out) / f"{name}.exr")).astype(np.float64)
                     for name in ("A", "B", "blended"))
    everywhere = np.ones(image.shape, bool)
    return {name: rel_mse(x, image, everywhere, variance)
            for name, x in (("a", a), ("b", b), ("average", 0.5 * (a + b)), ("blend", blended))}


def run(quick=False):
    settings = QUICK if quick else FULL
    figures = []
    with tempfile.TemporaryDirectory(prefix="autoblend-hd-") as tmp:
        tmp = pathlib.Path(tmp)
        home = tmp / "home"                       # an empty Dr.Jit kernel cache
        home.mkdir()
        resolution, time_s = settings["1080p"]
        compile_s = []
        for name in ("first", "cached"):
            wall, peak, summary = run_job(resolution, time_s, tmp / f"hd-{name}", home)
            compile_s.append(summary["mitsuba"]["header"]["compile_s"])
        header, budgets = summary["mitsuba"]["header"], summary["budgets"]
        figures += [
            {"name": "hd_compile_s_first", "value": compile_s[0], "unit": "s"},
            {"name": "hd_compile_s_cached", "value": compile_s[1], "unit": "s"},
            {"name": "hd_peak_rss_bytes_1080p", "value": peak, "unit": "bytes"},
            {"name": "hd_wall_over_2T_1080p", "value": wall / (2 * time_s), "unit": "x"},
            {"name": "hd_cycles_over_T_1080p", "value": budgets["Cycles"]["spent_s"] / time_s, "unit": "x"},
            {"name": "hd_mitsuba_over_T_1080p", "value": budgets["Mitsuba"]["spent_s"] / time_s, "unit": "x"},
            {"name": "hd_mitsuba_over_cycles_1080p", "value": budgets["Mitsuba"]["spent_s"] / budgets["Cycles"]["spent_s"],
             "unit": "x"},
            {"name": "hd_sppm_iterations_per_min_1080p", "value": 60.0 * header["samples"] / header["time_s"],
             "unit": "iterations/min"},
        ]
        resolution, time_s = settings["720p"]
        ratios = {"average": [], "best": []}
        over_2t = []
        for name in SCENES_720P[:1] if quick else SCENES_720P:
            scene = ROOT / "blend_files" / f"{name}.blend"
            errors = {}
            for key, budget in (("T", time_s), ("2T", 2 * time_s)):
                # The first job uses the 1080p jobs' kernel cache: is it kept across resolutions?
                cache = home if (name, key) == (SCENES_720P[0], "T") else None
                out = tmp / f"hd-720p-{name}-{key}"
                summary = run_job(resolution, budget, out, cache, scene)[2]
                if cache is not None:
                    figures += [{"name": "hd_compile_s_other_resolution", "unit": "s",
                                 "value": summary["mitsuba"]["header"]["compile_s"]},
                                {"name": "hd_features_over_exrs_720p", "unit": "x",
                                 "value": (out / "features.npz").stat().st_size
                                 / sum((out / f).stat().st_size for f in ("cycles.exr", "mitsuba.exr"))}]
                errors[key] = blend_errors(out, settings["reference_spp"])
            at_t = errors["T"]
            ratios["average"].append(at_t["blend"] / at_t["average"])
            ratios["best"].append(at_t["blend"] / min(at_t["a"], at_t["b"]))
            over_2t.append(at_t["blend"] / min(errors["2T"]["a"], errors["2T"]["b"]))
            figures += [{"name": f"hd_blend_over_{key}_720p_{name}", "value": values[-1], "unit": "x"}
                        for key, values in ratios.items()]
            figures.append({"name": f"hd_blend_over_better_2T_720p_{name}", "value": over_2t[-1], "unit": "x"})
        figures += [{"name": f"hd_blend_over_{key}_720p", "value": float(np.median(values)), "unit": "x"}
                    for key, values in ratios.items()]
        figures.append({"name": "hd_scenes_blend_lt_better_2T_720p", "value": sum(r < 1 for r in over_2t),
                        "unit": "scenes"})
    return figures
