"""Does Mitsuba render every supported feature as Cycles does?  The feature board, converged.

    python -m addon.bench [--samples 2048] [--camera-samples 256] [--runs 4] [--variants board,dof,ortho,border] [--json]

Opens ``blend_files/boards/features.blend`` (``blend_files/feature_board.py``: an object per
material, light and world feature) and runs the artist's own job on it (``pipeline.render_and_blend``,
Cycles path + Mitsuba path, ``--samples`` per pixel each, ``--runs`` independent seeds), then compares
the two renders region by region.  Each object of the board carries ``autoblend_feature``; its region
is the pixels whose centre ray (cast through Blender's camera) hits it, less a pixel at its edges,
where a pixel mixes objects.  The camera variants change the whole frame: ``dof`` (depth of field at
f/1.4 focused on the metal ball), ``ortho`` (orthographic), ``border`` (a render border at 50%
resolution), at ``--camera-samples``; their mean ratio is the whole frame's and their z the worst
of the frame's and its 8 x 8 pixel blocks'.

It prints, for each feature, ``agreement_mean_ratio_<feature>``: the worst channel's Cycles / Mitsuba
region-mean ratio as ``|ratio - 1|`` (0 is perfect), and ``agreement_z_<feature>``: the largest |z| of
the channels' differences over their standard error (from the per-pixel spread over the runs).  A
feature agrees when its ratio is within ``MEAN_TOLERANCE`` and its |z| within the limit printed as
``agreement_z_limit`` (family-wise false alarm ``FALSE_ALARM`` over all the run's regions and
channels, normal z); ``agreement_features_failed`` counts those that do not, and the exit code is 1
when any does.  The mean check needs converged renders: each region's standard error of the ratio is printed
as ``stderr_<feature>`` (at the defaults, 4 runs of 2048 samples, 0.4% in the noisiest region, the
coat's; about 20 minutes on two cores).

The Mitsuba renders come from the service (started here on the work folder, as ``batch.py`` does),
so this module imports only what the add-on does.  It needs the repository (the board, the trainer),
so the extension zip leaves it out (``blender_manifest.toml``, ``paths_exclude_pattern``); the other
benches are in ``bench/``.
"""

import argparse
import importlib
import json
import math
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
BOARD = ROOT / "blend_files" / "boards" / "features.blend"
FEATURE = "autoblend_feature"
WORLD = "world_hdri"
PAIR = "PATH_PATH"
MEAN_TOLERANCE = 0.01
FALSE_ALARM = 1e-3
BLOCK = 8
MIN_PIXELS = 24
FLOAT_FLOOR = 1e-4  # float32 rounding where a region has no noise (the sky seen directly)


def _dof(scene, bpy):
    camera = scene.camera.data
    camera.dof.use_dof, camera.dof.aperture_fstop = True, 1.4
    camera.dof.focus_object = bpy.data.objects["Ball_metal"]


def _ortho(scene, bpy):
    scene.camera.data.type, scene.camera.data.ortho_scale = "ORTHO", 7.5


def _border(scene, bpy):
    render = scene.render
    render.use_border, render.resolution_percentage = True, 50
    render.border_min_x, render.border_max_x, render.border_min_y, render.border_max_y = 0.2, 0.85, 0.15, 0.7


VARIANTS = {"board": None, "dof": _dof, "ortho": _ortho, "border": _border}


# ---- regions --------------------------------------------------------------------------------

def feature_labels(scene, depsgraph):
    """(H, W) int labels of the pixel centres' first hits, and the feature name of each label
    (-1: no feature).  Blender's pinhole camera; row 0 is the top of the image."""
    render = scene.render
    scale = render.resolution_percentage / 100
    width, height = int(render.resolution_x * scale), int(render.resolution_y * scale)
    camera = scene.camera
    top_right, _, bottom_left, top_left = (np.array(corner) for corner in camera.data.view_frame(scene=scene))
    origin, rotation = tuple(camera.matrix_world.translation), np.array(camera.matrix_world.to_3x3())
    names, labels = [], np.full((height, width), -1, np.int32)
    for row in range(height):
        for column in range(width):
            u, v = (column + 0.5) / width, (row + 0.5) / height
            direction = rotation @ (top_left + (top_right - top_left) * u + (bottom_left - top_left) * v)
            hit, _, _, _, obj, _ = scene.ray_cast(depsgraph, origin, tuple(direction / np.linalg.norm(direction)))
            name = (obj.original.get(FEATURE) if hit else WORLD)
            if name is not None:
                if name not in names:
                    names.append(name)
                labels[row, column] = names.index(name)
    return _eroded(labels), names


def _eroded(labels):
    """Labels with every pixel that has a neighbour of another label set to -1."""
    padded = np.pad(labels, 1, mode="edge")
    height, width = labels.shape
    same = np.ones(labels.shape, bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            same &= padded[dy:dy + height, dx:dx + width] == labels
    return np.where(same, labels, -1)


def block_labels(height, width, block=BLOCK):
    """Labels of ``block`` x ``block`` regions (partial blocks at the edges left out) and their names."""
    rows, columns = height // block, width // block
    labels = np.full((height, width), -1, np.int32)
    grid = np.arange(rows * columns, dtype=np.int32).reshape(rows, columns)
    labels[:rows * block, :columns * block] = np.kron(grid, np.ones((block, block), np.int32))
    return labels, [f"block_{i}" for i in range(rows * columns)]


# ---- statistics -----------------------------------------------------------------------------

def region_agreement(runs_a, runs_b, labels, count):
    """Compare independent runs (R, H, W, 3) of two renderers over the regions of ``labels``.

    Returns ``(ratio, z, stderr, pixels)``: (count, 3) region-mean ratios A / B, z-scores of the
    differences, the differences' standard errors relative to B's mean (the noise of the ratio), and
    (count,) pixels per region.  The
    standard error of a region mean comes from the per-pixel variance over runs, pooled over the
    region's pixels (pixels of one run are independent: many degrees of freedom even with few runs).
    Regions black in both get ratio 1 and z 0.
    """
    runs_a, runs_b = (np.asarray(r, np.float64) for r in (runs_a, runs_b))
    if len(runs_a) < 2 or len(runs_b) < 2:
        raise ValueError("the comparison needs at least two independent runs of each renderer")
    flat = labels.ravel()
    inside = flat >= 0
    pixels = np.bincount(flat[inside], minlength=count).astype(np.float64)

    def sums(image):  # (H, W, 3) -> (count, 3) region sums
        values = image.reshape(-1, 3)[inside]
        return np.stack([np.bincount(flat[inside], values[:, c], minlength=count) for c in range(3)], 1)

    n = np.maximum(pixels, 1)[:, None]
    means, variances = [], []
    for runs in (runs_a, runs_b):
        means.append(sums(runs.mean(axis=0)) / n)
        variances.append(sums(runs.var(axis=0, ddof=1)) / n ** 2 / len(runs))
    floor = FLOAT_FLOOR * np.maximum(np.abs(means[0]), np.abs(means[1]))
    spread = np.sqrt(variances[0] + variances[1] + floor ** 2)
    difference = means[0] - means[1]
    z = np.divide(difference, spread, out=np.zeros_like(difference), where=spread > 0)
    ratio = np.divide(means[0], means[1], out=np.ones_like(difference), where=means[1] != 0)
    stderr = np.divide(spread, np.abs(means[1]), out=np.zeros_like(difference), where=means[1] != 0)
    return ratio, z, stderr, pixels


def z_limit(tests, false_alarm=FALSE_ALARM):
    """Two-sided normal z limit for ``tests`` comparisons at family-wise ``false_alarm`` (Bonferroni)."""
    p = false_alarm / max(tests, 1)
    lo, hi = 0.0, 40.0
    for _ in range(100):  # bisect erfc(z / sqrt 2) = p
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if math.erfc(mid / math.sqrt(2)) > p else (lo, mid)
    return hi


# ---- the runs -------------------------------------------------------------------------------

def _renders(pkg, scene, workdir, samples, runs, client, progress):
    """(runs, H, W, 3) Cycles and Mitsuba renders of the artist's job on ``scene``."""
    model = pkg.preferences.default_model("", PAIR)
    a, b = [], []
    for seed in range(runs):
        files = pkg.pipeline.render_and_blend(scene, workdir / f"run{seed}", None, model, client,
                                              lambda f, m, s=seed: progress(seed, f, m), algorithms=PAIR,
                                              seed=seed, check_agreement=False, samples=samples)
        with np.load(files["features"], allow_pickle=False) as data:
            a.append(data["a"])
            b.append(data["b"])
    return np.stack(a), np.stack(b)


def measure(pkg, blend, variants, samples, camera_samples, runs, workdir, client, log=print):
    """Rows ``(feature, ratio, z, stderr, pixels)`` of every variant's regions."""
    import bpy

    rows = []
    for variant in variants:
        bpy.ops.wm.open_mainfile(filepath=str(blend))
        scene = bpy.context.scene
        if VARIANTS[variant] is not None:
            VARIANTS[variant](scene, bpy)
        started, spp = time.monotonic(), samples if variant == "board" else camera_samples

        def progress(seed, fraction, message):
            log(f"  {variant} run {seed + 1}/{runs}: {fraction:4.0%} {message}")

        a, b = _renders(pkg, scene, workdir / variant, spp, runs, client, progress)
        if variant == "board":
            labels, names = feature_labels(scene, bpy.context.evaluated_depsgraph_get())
            if labels.shape != a.shape[1:3]:
                raise RuntimeError(f"{variant}: regions of {labels.shape} for renders of {a.shape[1:3]}")
            ratio, z, stderr, pixels = region_agreement(a, b, labels, len(names))
            rows += [(name, ratio[i], z[i], stderr[i], pixels[i]) for i, name in enumerate(names)
                     if pixels[i] >= MIN_PIXELS]
        else:
            # The whole frame's mean, and the z of every block beside the frame's own.
            ratio, z, stderr, pixels = region_agreement(a, b, np.zeros(a.shape[1:3], np.int32), 1)
            labels, names = block_labels(*a.shape[1:3])
            blocks = region_agreement(a, b, labels, len(names))
            rows.append((f"camera_{variant}", ratio[0], np.concatenate([z, blocks[1]]), stderr[0], pixels[0]))
        log(f"{variant}: {runs} runs of {spp} samples in {time.monotonic() - started:.0f} s")
    return rows


def figures(rows):
    """The printed figures: per feature the ratio and |z|; the limit and the failures."""
    limit = z_limit(sum(np.size(z) for _, _, z, _, _ in rows))
    out, failed = [], 0
    for feature, ratio, z, stderr, pixels in rows:
        off, worst = float(np.abs(np.asarray(ratio) - 1).max()), float(np.abs(z).max())
        failed += not (off <= MEAN_TOLERANCE and worst <= limit)  # NaN fails
        out += [(f"agreement_mean_ratio_{feature}", off, "abs(ratio-1)"), (f"agreement_z_{feature}", worst, "|z|"),
                (f"stderr_{feature}", float(np.max(stderr)), "relative")]
    out += [("agreement_z_limit", limit, "|z|"), ("agreement_features_failed", failed, "features")]
    return out, failed


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blend", default=str(BOARD), help="the board .blend (default: %(default)s)")
    parser.add_argument("--samples", type=int, default=2048, help="samples per pixel of each run, each renderer")
    parser.add_argument("--camera-samples", type=int, default=256, help="the same for the camera variants")
    parser.add_argument("--runs", type=int, default=4, help="independent runs of each renderer (at least 2)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, of: " + ", ".join(VARIANTS))
    parser.add_argument("--resolution", help="WxH instead of the board's own (for a quick look)")
    parser.add_argument("--workdir", help="where the jobs write (default: a temporary folder)")
    parser.add_argument("--json", action="store_true", help="JSON lines {name, value, unit}")
    args = parser.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or args.runs < 2 or min(args.samples, args.camera_samples) < 1:
        parser.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}" if unknown
                     else "--runs must be at least 2 and the samples at least 1")
    blend = pathlib.Path(args.blend).resolve()
    if not blend.is_file():
        parser.error(f"board not found: {blend} (make it: python -m blend_files.feature_board)")
    pkg = importlib.import_module(__package__)
    for module in ("preferences", "properties", "service_client", "pipeline"):
        importlib.import_module(f"{pkg.__name__}.{module}")
    log = (lambda line: print(line, file=sys.stderr, flush=True))
    with tempfile.TemporaryDirectory(prefix="autoblend-bench-") as tmp:
        workdir = pathlib.Path(args.workdir or tmp).resolve()
        workdir.mkdir(parents=True, exist_ok=True)
        process = pkg.service_client.launch(sys.executable, str(ROOT), workdir)
        try:
            for _ in process.ready_steps():
                time.sleep(0.1)
            if args.resolution:
                blend = _resized(blend, args.resolution, workdir)
            rows = measure(pkg, blend, variants, args.samples, args.camera_samples, args.runs, workdir, process.client,
                           log)
        finally:
            process.stop()
    results, failed = figures(rows)
    for name, value, unit in results:
        print(json.dumps({"name": name, "value": value, "unit": unit}) if args.json
              else f"{name:48s} {value:10.4g}  {unit}")
    log(f"median region standard error {statistics.median(float(np.max(r[3])) for r in rows):.2%}")
    return 1 if failed else 0


def _resized(blend, resolution, workdir):
    """A copy of the board at ``resolution`` (WxH) in ``workdir``."""
    import bpy

    width, height = (int(v) for v in resolution.lower().split("x"))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = width, height
    copy = workdir / blend.name
    bpy.ops.wm.save_as_mainfile(filepath=str(copy), copy=True, relative_remap=True)
    return copy


if __name__ == "__main__":
    sys.exit(main())
