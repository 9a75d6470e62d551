"""The Blender half of a training-set capture: export a .blend to a scene package, render Cycles.

    python -m blend_files.cycles_capture SCENE.blend --package DIR --resolution 64 \
        --max-path-length 10 [--plan PLAN.json] [--random-seed N]

``trainer/data/trainset.py`` runs this in a subprocess (the trainer never imports bpy).  The scene is
rendered at ``--resolution`` x ``--resolution`` pixels; the package is exported at that resolution
so that Mitsuba renders the same pixels.  ``PLAN.json`` lists the Cycles renders to make, one at a
time, as ``[{"out": "x.exr", "time_s": 0.5, "seed": 3}, ...]``; each EXR (addon/cycles.py) is written
atomically, then its sidecar ``x.exr.json`` (what ``render_cycles`` returned plus the budget):
a file with its sidecar is complete, and a complete file is not rendered again (a killed build
resumes).  One line per render goes to stdout.

``--frame W H``: the capture is the centred ``--resolution`` square of a W x H frame (Blender's
render border, exported as the package camera's crop).  A plan step may then give ``samples``
instead of ``time_s`` (a fixed amount of work).  ``--calibrate OUT.json`` also exports the whole
frame to ``PACKAGE_full`` (the Mitsuba members' calibration) and times Cycles on the whole frame at
1 and 5 samples per pixel: OUT.json gets ``{"cycles_s_per_sample": ...}``.

``--random-seed N``: SCENE.blend is the training set's random scene of seed N
(``random_scene.training_scene``); when the file does not exist yet it is generated and saved
there first (atomically: written beside it, then renamed), so a resumed capture reuses it.
"""

import argparse
import json
import os
import pathlib
import sys



def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("blend_file", type=pathlib.Path)
    parser.add_argument("--package", type=pathlib.Path, required=True, help="scene package folder to write")
    parser.add_argument("--resolution", type=int, required=True, help="width and height in pixels")
    parser.add_argument("--max-path-length", type=int, required=True, help="segments, as Mitsuba's max_depth")
    parser.add_argument("--plan", type=pathlib.Path, help="JSON list of Cycles renders to make")
    parser.add_argument("--random-seed", type=int, help="generate SCENE.blend as this seed's random scene if missing")
    parser.add_argument("--frame", type=int, nargs=2, metavar=("W", "H"), help="capture the centred crop of this frame")
    parser.add_argument("--calibrate", type=pathlib.Path, help="time Cycles on the whole frame into this JSON")
    parser.add_argument("--guiding", action="store_true", help="calibrate Cycles with path guiding")
    return parser.parse_args(argv)


def centred_border(render, frame, side):
    """Blender's render border on the centred ``side`` x ``side`` square of ``frame``.  Each edge is a
    quarter pixel inside its pixel boundary: Blender truncates ``border * size`` in float32, and an
    exact ratio can land a hair below its integer."""
    (width, height), pixels = frame, []
    for size in (width, height):
        low = (size - side) // 2
        pixels.append(((low + 0.25) / size, (low + side + 0.25) / size))
    (render.border_min_x, render.border_max_x), (render.border_min_y, render.border_max_y) = pixels
    render.use_border = True


def write_json(path, data):
    """``data`` as JSON at ``path``, atomically (written beside it, then renamed)."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1), "utf-8")
    os.replace(tmp, path)


def write_sidecar(out, info):
    write_json(f"{out}.json", info)


def rendered(step):
    """Whether ``step``'s file and its sidecar exist, for the same budget and seed."""
    sidecar = pathlib.Path(f"{step['out']}.json")
    if not (sidecar.is_file() and pathlib.Path(step["out"]).is_file()):
        return False
    info = json.loads(sidecar.read_text("utf-8"))
    return (info.get("time_s") == step["time_s"] and info.get("seed") == step["seed"]
            and info.get("samples_asked") == step.get("samples"))


def generate(blend_file, seed):
    """Save the training set's random scene of ``seed`` to ``blend_file`` atomically."""
    from blend_files import random_scene
    from testing import blender_parts
    random_scene.training_scene(seed)
    # Same folder, so the paths made relative to it (the sky map) stay right after the rename.
    tmp = blender_parts.save(blend_file.with_name(f".{blend_file.stem}.tmp.blend"))
    os.replace(tmp, blend_file)


def main(argv):
    args = parse_args(argv)
    if args.random_seed is not None and not args.blend_file.is_file():
        generate(args.blend_file, args.random_seed)
    if not args.blend_file.is_file():
        print(f"error: blend file not found: {args.blend_file}", file=sys.stderr)
        return 2
    import bpy
    from addon.cycles import render_cycles
    from addon.export import export_scene

    bpy.ops.wm.open_mainfile(filepath=str(args.blend_file.resolve()))
    scene = bpy.context.scene
    scene.render.resolution_percentage = 100
    depsgraph = bpy.context.evaluated_depsgraph_get()
    if args.frame:
        scene.render.resolution_x, scene.render.resolution_y = args.frame
        scene.render.use_border = False
        if args.calibrate:
            export_scene(scene, depsgraph, args.package.with_name(f"{args.package.name}_full"), args.max_path_length)
            calibrate(scene, args.calibrate, args.max_path_length, args.guiding, render_cycles)
        centred_border(scene.render, args.frame, args.resolution)
    else:
        scene.render.resolution_x = scene.render.resolution_y = args.resolution
    export_scene(scene, depsgraph, args.package, args.max_path_length)
    plan = json.loads(args.plan.read_text("utf-8")) if args.plan else []
    for i, step in enumerate(plan):
        if rendered(step):
            continue  # rendered before the capture was killed, not filed yet: kept (resume)
        work = {"samples": step["samples"]} if step.get("samples") else {"time_s": step["time_s"]}
        info = render_cycles(scene, step["out"], seed=step["seed"], max_path_length=args.max_path_length,
                             guiding=step.get("guiding", False), **work)
        write_sidecar(step["out"], {**info, "time_s": step["time_s"], "seed": step["seed"],
                                    "samples_asked": step.get("samples")})
        print(f"cycles {i + 1}/{len(plan)} {step['time_s']:g} s seed {step['seed']}: "
              f"{info['samples']} samples in {info['render_s']:.2f} s", flush=True)
    return 0


def calibrate(scene, out, max_path_length, guiding, render_cycles):
    """Cycles' seconds per sample on the whole frame on this machine idle
    (``addon.core.budget.seconds_per_sample``) into ``out``."""
    from addon.core.budget import seconds_per_sample
    target = out.with_name(f".{out.stem}.exr")

    def render(samples):
        render_cycles(scene, target, samples=samples, seed=0, max_path_length=max_path_length, guiding=guiding)
        target.unlink()

    write_json(out, {"cycles_s_per_sample": seconds_per_sample(render)})


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]))
