"""Benchmarks of the Blender side: export speed and Cycles <-> Mitsuba agreement.

``python -m bench.blender [--json]`` prints a table, or JSON lines ``{"name", "value", "unit"}``:
- ``export_s_per_mtri``: seconds per million triangles to export a ~1M-triangle scene (a subdivided
  grid, instanced);
- ``agreement_mean_ratio_<scene>``: the worst channel's Cycles / Mitsuba image-mean ratio, as
  ``|ratio - 1|`` (0 is perfect), and ``agreement_z_<scene>``: the root-mean-square z-score of the
  region means (about 1 when the renderers differ by noise only), at 64x64 with equal time.
The Mitsuba side runs as ``python -m trainer render`` in a subprocess: the add-on never imports it.
``agreement`` (numpy only) is the statistic the tests use too.

``python -m bench.blender --suite boards [--scenes metal,glass] [--json]`` prints the same two
figures for each material board (``blend_files/material_board.py``: one board per feature of the
Principled BSDF and the Glossy / Glass nodes) as ``agreement_mean_ratio_board_<feature>`` and
``agreement_z_board_<feature>``, at 64x64 with equal time.

``python -m bench.blender --suite fuzz --scenes N [--json]`` is the agreement fuzzing: N hard random
scenes (``blend_files/random_scene.py``, ``hard=True``, seeds 0..N-1), each exported, rendered by
Cycles and by Mitsuba's tagged path tracer at fixed sample counts (``FUZZ``), and judged by the
z-scores of its region means and image mean against one limit corrected for every comparison of
the run (``fuzz_limit``).  It prints the worst scenes (stderr) and ``agreement_fuzz_scenes``
(scenes the exporter accepted), ``agreement_fuzz_failures`` (of those, scenes beyond the limit),
``agreement_fuzz_refused`` and ``agreement_fuzz_limit_z``.
"""

import argparse
import contextlib
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

BLOCK = 8
FLOAT_FLOOR = 1e-4


def region_means(images, block=BLOCK):
    """(runs, regions, 3) means of ``block`` x ``block`` pixel regions of (runs, H, W, 3) images."""
    images = np.asarray(images, dtype=np.float64)
    runs, height, width, _ = images.shape
    h, w = height // block * block, width // block * block
    tiles = images[:, :h, :w].reshape(runs, h // block, block, w // block, block, 3)
    return tiles.mean(axis=(2, 4)).reshape(runs, -1, 3)


def _region_variance(images, block):
    """Variance of each region mean of one run, from the per-pixel spread over independent runs."""
    per_pixel = np.asarray(images, dtype=np.float64).var(axis=0, ddof=1)[None]
    return region_means(per_pixel, block)[0] / block ** 2


def agreement(cycles_runs, mitsuba_runs, block=BLOCK):
    """Compare independent runs of two renderers of one scene.

    Returns ``{"mean_ratio": (3,) Cycles / Mitsuba image means, "z": (regions, 3) z-scores of the
    region means}``.  The standard error of a region mean comes from the per-pixel variance over
    runs (pixels of one run are independent), pooled over the region's pixels: many degrees of
    freedom even with few runs; a relative ``FLOAT_FLOOR`` stands in for noise where there is none.
    Regions black in both renderers get z = 0.
    """
    cycles_runs, mitsuba_runs = np.asarray(cycles_runs, np.float64), np.asarray(mitsuba_runs, np.float64)
    if len(cycles_runs) < 2 or len(mitsuba_runs) < 2:
        raise ValueError("agreement needs at least two independent runs of each renderer")
    means = [region_means(r, block).mean(axis=0) for r in (cycles_runs, mitsuba_runs)]
    variances = [_region_variance(r, block) / len(r) for r in (cycles_runs, mitsuba_runs)]
    # Pixels with no noise (the world or a light seen directly) still differ by float32 rounding:
    # a relative floor keeps such a region from giving an enormous z for a 1e-7 difference.
    floor = FLOAT_FLOOR * np.maximum(np.abs(means[0]), np.abs(means[1]))
    spread = np.sqrt(variances[0] + variances[1] + floor ** 2)
    difference = means[0] - means[1]
    z = np.divide(difference, spread, out=np.zeros_like(difference), where=spread > 0)
    ratio = cycles_runs.mean(axis=(0, 1, 2)) / mitsuba_runs.mean(axis=(0, 1, 2))
    return {"mean_ratio": ratio, "z": z}


# ---- the benchmark ----------------------------------------------------------------------------

def _export_speed(tmp):
    import bpy

    from addon.export import export_scene

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=500, y_subdivisions=500, size=2.0)
    grid = bpy.context.object
    grid.data.shade_smooth()
    grid.data.materials.append(_diffuse_material())
    for i in range(1, 4):  # three more instances: ~2M triangles written once, ~2M referenced
        copy = bpy.data.objects.new(f"Grid.{i}", grid.data)
        copy.location = (2.5 * i, 0, 0)
        scene.collection.objects.link(copy)
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    camera.location = (0, 0, 5)
    scene.collection.objects.link(camera)
    scene.camera = camera
    depsgraph = bpy.context.evaluated_depsgraph_get()
    triangles = sum(len(o.data.loop_triangles) for o in scene.objects if o.type == "MESH")
    start = time.perf_counter()
    export_scene(scene, depsgraph, pathlib.Path(tmp) / "grid")
    return (time.perf_counter() - start) / (triangles / 1e6)


def _diffuse_material():
    import bpy

    material = bpy.data.materials.new("Grey")
    tree = material.node_tree
    tree.nodes.clear()
    bsdf = tree.nodes.new("ShaderNodeBsdfDiffuse")
    tree.links.new(bsdf.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


# The add-on has no OpenEXR module and Blender's image API cannot read multi-part files: the
# trainer's reader converts the renders in a subprocess, as ``python -m trainer render`` renders.
_TO_NPY = "import sys, numpy as np; from trainer.data.exr import read_exr, rgb; " \
          "[np.save(f + '.npy', rgb(read_exr(f))) for f in sys.argv[1:]]"


def _read_rgb(paths):
    """(H, W, 3) float32 R, G, B of each EXR file."""
    subprocess.run([sys.executable, "-c", _TO_NPY, *map(str, paths)], check=True, capture_output=True,
                   cwd=pathlib.Path(__file__).resolve().parent.parent)
    return [np.load(f"{path}.npy") for path in paths]


def _scene_agreement(name, build, tmp, time_s, runs, max_path_length):
    """(|ratio - 1| of the worst channel's image mean, rms z of the region means) of the scene
    ``build()`` makes, rendered ``runs`` times by each renderer for ``time_s`` seconds."""
    import bpy

    from addon.cycles import render_cycles
    from addon.export import export_scene

    folder = pathlib.Path(tmp) / name
    scene = build()
    package = export_scene(scene, bpy.context.evaluated_depsgraph_get(), folder / "pkg", max_path_length)
    cycles_files, mitsuba_files = [], []
    for seed in range(runs):
        cycles_files.append(folder / f"c{seed}.exr")
        render_cycles(scene, cycles_files[-1], time_s=time_s, seed=seed, max_path_length=max_path_length)
        mitsuba_files.append(folder / f"m{seed}.exr")
        subprocess.run([sys.executable, "-m", "trainer", "render", "--scene", str(package), "--algorithm", "path",
                        "--time", str(time_s), "--seed", str(1000 + seed), "--out", str(mitsuba_files[-1])],
                       check=True, capture_output=True, cwd=pathlib.Path(__file__).resolve().parent.parent)
    cycles_runs, mitsuba_runs = _read_rgb(cycles_files), _read_rgb(mitsuba_files)
    result = agreement(cycles_runs, mitsuba_runs)
    return float(np.abs(result["mean_ratio"] - 1).max()), float(np.sqrt(np.mean(result["z"] ** 2)))


def _builders(suite, names, resolution, tmp):
    """``(feature name, scene builder)`` of the test scenes or of the material boards."""
    if suite == "boards":
        from blend_files.material_board import board
        return [(f"board_{name}", lambda name=name: board(name, resolution)) for name in names]
    from testing import blender_scenes
    return [(name, lambda name=name: blender_scenes.build(name, resolution, tmp)) for name in names]


# ---- agreement fuzzing ------------------------------------------------------------------------

# 24x24 px (9 regions of 8x8), 3 independent runs per renderer, path length 6 segments.
FUZZ = {"resolution": 24, "runs": 3, "cycles_spp": 128, "mitsuba_spp": 256, "max_path_length": 6}
# Family-wise false-failure probability of a fuzz run, for normal z-scores.  The pooled variances
# have >= 128 degrees of freedom per renderer, whose tails near z = 5-6 are up to ~10x the
# normal's: the real rate stays below 1e-4.
FUZZ_FALSE_FAILURE = 1e-5
_ROOT = pathlib.Path(__file__).resolve().parent.parent
# Mitsuba half of the fuzzing, run once for all packages (``spp runs package...``): m<k>.npy beside
# each package, seeds 100 + k.
_MITSUBA_FIXED = """
import sys, numpy as np, mitsuba as mi
import trainer.render.mitsuba.tagged_path
from trainer.render.mitsuba.scene import load_scene
spp, runs = int(sys.argv[1]), int(sys.argv[2])
for package in sys.argv[3:]:
    loaded = load_scene(package)
    integrator = mi.load_dict({"type": "autoblend_path", "max_depth": loaded.max_depth})
    for k in range(runs):
        image = mi.render(loaded.mi_scene, integrator=integrator, spp=spp, seed=100 + k)
        np.save(f"{package}/../m{k}.npy", np.array(image))
"""


def fuzz_limit(comparisons, false_failure=FUZZ_FALSE_FAILURE):
    """The |z| limit that pure noise exceeds in any of ``comparisons`` normal z-scores with
    probability ``false_failure`` (Bonferroni)."""
    return statistics.NormalDist().inv_cdf(1.0 - false_failure / (2.0 * comparisons))


def fuzz_renders(seeds, tmp):
    """Build, export and render the hard random scenes of ``seeds`` (files under ``tmp``).

    One row per seed: ``{"seed", "features", "refused"}`` (``refused``: the exporter's message, or
    None) and, for accepted scenes, ``"cycles"`` and ``"mitsuba"``: the runs' (H, W, 3) images.
    """
    import bpy

    from addon.cycles import render_cycles
    from addon.export import ExportError, export_scene

    from blend_files.random_scene import build
    rows, packages, cycles_files = [], [], []
    for seed in seeds:
        folder = pathlib.Path(tmp) / f"fuzz_{seed}"
        scene = build(seed, FUZZ["resolution"], hard=True)
        row = {"seed": seed, "features": scene.get("autoblend_hard", ""), "refused": None}
        rows.append(row)
        try:
            packages.append(export_scene(scene, bpy.context.evaluated_depsgraph_get(), folder / "pkg",
                                         FUZZ["max_path_length"]))
        except ExportError as error:
            row["refused"] = str(error)
            continue
        for k in range(FUZZ["runs"]):
            cycles_files.append(folder / f"c{k}.exr")
            render_cycles(scene, cycles_files[-1], samples=FUZZ["cycles_spp"], seed=k,
                          max_path_length=FUZZ["max_path_length"])
    if packages:
        subprocess.run([sys.executable, "-c", _MITSUBA_FIXED, str(FUZZ["mitsuba_spp"]), str(FUZZ["runs"]),
                        *map(str, packages)], check=True, capture_output=True, cwd=_ROOT)
    cycles = iter(_read_rgb(cycles_files) if cycles_files else [])
    for row, package in zip((row for row in rows if row["refused"] is None), packages):
        row["cycles"] = [next(cycles) for _ in range(FUZZ["runs"])]
        row["mitsuba"] = [np.load(package.parent / f"m{k}.npy") for k in range(FUZZ["runs"])]
    return rows


def fuzz_judge(rows, false_failure=FUZZ_FALSE_FAILURE):
    """Judge ``fuzz_renders`` rows: returns the |z| limit and adds to each accepted row ``"max_z"``
    (largest |z| of its region and image means), ``"ratio"`` (the channel's Cycles / Mitsuba image
    mean furthest from 1) and ``"fails"`` (max_z beyond the limit, which covers every comparison
    of the accepted scenes)."""
    accepted = [row for row in rows if row["refused"] is None]
    regions = (FUZZ["resolution"] // BLOCK) ** 2
    limit = fuzz_limit(max(1, len(accepted)) * 3 * (regions + 1), false_failure)
    for row in accepted:
        by_region = agreement(row["cycles"], row["mitsuba"])
        whole = agreement(row["cycles"], row["mitsuba"], block=FUZZ["resolution"])
        row["max_z"] = float(max(np.abs(by_region["z"]).max(), np.abs(whole["z"]).max()))
        row["ratio"] = float(by_region["mean_ratio"][np.argmax(np.abs(by_region["mean_ratio"] - 1))])
        row["fails"] = row["max_z"] > limit
    return limit


@contextlib.contextmanager
def _stdout_to_stderr():
    """Send file descriptor 1 to stderr: Blender prints each saved render there, which would
    break the JSON lines on stdout."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def fuzz_figures(count):
    """Yield the fuzzing's ``(name, value, unit)`` rows; the worst scenes go to stderr."""
    with tempfile.TemporaryDirectory(prefix="autoblend-fuzz-") as tmp, _stdout_to_stderr():
        rows = fuzz_renders(range(count), tmp)
    limit = fuzz_judge(rows)
    accepted = [row for row in rows if row["refused"] is None]
    for row in sorted(accepted, key=lambda r: -r["max_z"])[:10]:
        print(f"seed {row['seed']:4d}  max |z| {row['max_z']:8.2f}  ratio {row['ratio']:.4f}  "
              f"{'FAILS' if row['fails'] else 'ok   '}  {row['features']}", file=sys.stderr)
    for row in rows:
        if row["refused"] is not None:
            print(f"seed {row['seed']:4d}  refused: {row['refused']}", file=sys.stderr)
    yield "agreement_fuzz_scenes", len(accepted), "scenes"
    yield "agreement_fuzz_failures", sum(row["fails"] for row in accepted), "scenes"
    yield "agreement_fuzz_refused", len(rows) - len(accepted), "scenes"
    yield "agreement_fuzz_limit_z", limit, "|z|"


def measure(scenes, resolution=64, time_s=4.0, runs=3, max_path_length=6, suite="agreement"):
    """``(name, value, unit)`` rows: the export speed (agreement suite), then each scene's agreement.
    Blender's render messages go to stderr, so that stdout holds the rows only."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="autoblend-bench-") as tmp, _stdout_to_stderr():
        if suite == "agreement":
            rows.append(("export_s_per_mtri", _export_speed(tmp), "s"))
        for name, build in _builders(suite, scenes, resolution, tmp):
            ratio, z = _scene_agreement(name, build, tmp, time_s, runs, max_path_length)
            rows += [(f"agreement_mean_ratio_{name}", ratio, "abs(ratio-1)"), (f"agreement_z_{name}", z, "rms z")]
    return rows


DEFAULT_SCENES = "cornell,glass,mirror,rough_metal,smooth,textured,envmap,point_spot"


def _default_scenes(suite):
    if suite == "boards":
        from blend_files.material_board import BOARDS, NODE_BOARDS
        return ",".join([*BOARDS, *NODE_BOARDS])
    return DEFAULT_SCENES


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m bench.blender", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines instead of a table")
    parser.add_argument("--suite", choices=("agreement", "boards", "fuzz"), default="agreement",
                        help="agreement: export speed and the test scenes' agreement; boards: the material "
                             "boards' agreement, one per feature; fuzz: agreement fuzzing")
    parser.add_argument("--scenes", default=None,
                        help="agreement: test scene names (default: %s); boards: board names (default: all); "
                             "fuzz: the number of random scenes" % DEFAULT_SCENES)
    parser.add_argument("--time", type=float, default=4.0, help="seconds per render and renderer")
    parser.add_argument("--runs", type=int, default=3, help="independent runs per renderer")
    args = parser.parse_args(argv)
    os.environ.setdefault("BLENDER_USER_RESOURCES", str(pathlib.Path(__file__).resolve().parent.parent / ".blender-user"))
    if args.suite == "fuzz":
        if not (args.scenes or "").isdigit():
            parser.error(f"--suite fuzz takes --scenes N (a number of scenes), got {args.scenes!r}")
        rows = fuzz_figures(int(args.scenes))
    else:
        rows = measure((args.scenes or _default_scenes(args.suite)).split(","), time_s=args.time, runs=args.runs,
                       suite=args.suite)
    for name, value, unit in rows:
        line = json.dumps({"name": name, "value": value, "unit": unit}) if args.json else f"{name:40s} {value:12.5g} {unit}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
